"""GL render objects: the textures a ray caster samples.

* :class:`VolumeRenderObject` -- a Volume, a TransferFunction and a camera; the volume as
  one single-resolution 3-D texture (the traditional pipeline, the reference ``full`` mode).
* :class:`MultiResolutionObject` -- adds the pre-processing pipeline and the texture manager:
  the packed atlas and the index texture, re-packed when the TF or the budget changes (the
  cached pyramid is reused).

Both own their GL textures and free them in :meth:`release` (also usable as context managers).
Both carry the blend mode (:class:`mrviewer.projection.Projection`: compositing or a MIP, MinIP or
average projection with its window) and the crop box (:class:`mrviewer.crop.CropBox`), which
decide with the TF which blocks are visible: :attr:`VolumeRenderObject.classification` is the TF
for compositing and the projection's stand-in TF otherwise, and blocks outside the crop box are
invisible.
Texel encoding: integer data is stored as ``v - vmin`` in 16-bit (8-bit for uint8) normalized
texels when the range fits, otherwise rescaled; ``u_value_scale`` turns a fetched texel into
the normalized value ``u = (v - vmin) / (vmax - vmin)`` that indexes the TF table.
"""
from __future__ import annotations

import numpy as np

from ..preprocess.blocking import block_grid, block_min_max
from ..camera import Camera, model_matrix
from ..errors import InputError
from ..preprocess.packing import INDEX_INVISIBLE
from ..preprocess.pipeline import update
from ..preprocess.skipping import INDEX_SKIP_WHOLE, skippable_blocks
from ..crop import CropBox, block_mask
from ..projection import Projection, classification

LUT_SIZE = 4096


def max_texture_size(ctx) -> int:
    """GL_MAX_3D_TEXTURE_SIZE of the context (2048 where the driver does not say)."""
    return int(ctx.info.get("GL_MAX_3D_TEXTURE_SIZE", 2048))


def texel_encoding(dtype, vmin: float, vmax: float):
    """(moderngl dtype, numpy storage dtype, max texel integer, exact) for the value range."""
    span = vmax - vmin
    if np.issubdtype(dtype, np.integer) and np.dtype(dtype).itemsize == 1 and span <= 255:
        return "f1", np.uint8, 255, True
    if np.issubdtype(dtype, np.integer) and span <= 65535:
        return "nu2", np.uint16, 65535, True
    return "nu2", np.uint16, 65535, False


def encode(values: np.ndarray, vmin: float, vmax: float, enc) -> np.ndarray:
    """Volume values -> texel integers (exact ``v - vmin`` when the encoding is exact)."""
    _, store, top, exact = enc
    if exact:
        # v - vmin in the texel type with modular arithmetic: exact because 0 <= v - vmin <= top,
        # and one temporary of the texel size instead of int32 copies.
        out = values.astype(store)
        out -= store(int(vmin) % (top + 1))
        return out
    span = max(vmax - vmin, 1e-30)
    return np.rint((values.astype(np.float32) - np.float32(vmin)) * np.float32(top / span)).clip(0, top).astype(store)


def value_scale(vmin: float, vmax: float, enc) -> float:
    """Factor from a fetched normalized texel to u in [0, 1] over [vmin, vmax]."""
    _, _, top, exact = enc
    return top / max(vmax - vmin, 1e-30) if exact else 1.0


class VolumeRenderObject:
    """A volume with its TF and camera, as one single-resolution 3-D texture.

    Parameters
    ----------
    ctx : moderngl.Context
    volume : Volume
    tf : TransferFunction
    camera : Camera, optional
    block_size : int
        Block edge of the empty-space-skipping grid (same blocks as the multi-resolution path).
    value_range : (vmin, vmax), optional
        Range the texels and the TF table are normalized over (default: the volume's); must
        contain the volume's values.
    projection : Projection, optional
        The blend mode (default compositing); a projection without a window gets the volume's
        :func:`mrviewer.windowing.default_window`.
    crop : CropBox, optional
        Render only inside this patient-space box.
    """

    mode_default = "full"

    def __init__(self, ctx, volume, tf, camera: Camera | None = None, *, block_size: int = 16,
                 block_stats=None, value_range=None, projection: Projection | None = None,
                 crop: CropBox | None = None):
        self.ctx = ctx
        self.volume = volume
        self.tf = tf
        self.camera = camera or Camera()
        self.block_size = block_size
        self.vmin, self.vmax = volume.value_range
        if value_range is not None:
            if value_range[0] > self.vmin or value_range[1] < self.vmax:
                raise ValueError(f"value_range {value_range} does not contain the volume's {volume.value_range}")
            self.vmin, self.vmax = float(value_range[0]), float(value_range[1])
        self.encoding = texel_encoding(volume.voxels.dtype, self.vmin, self.vmax)
        self.value_scale = value_scale(self.vmin, self.vmax, self.encoding)
        self.grid = block_grid(volume.voxels.shape, block_size)      # (nbz, nby, nbx)
        self.max_texture = max_texture_size(ctx)
        self._stats = block_stats
        self._set_projection_state(projection)
        self.crop = crop
        self._full = None
        self._lut = None
        self._occupancy = None
        self._upload_tf()

    # -- geometry ---------------------------------------------------------------------------
    @property
    def dims(self) -> tuple[int, int, int]:
        return self.volume.shape_xyz

    @property
    def model(self) -> np.ndarray:
        return model_matrix(self.dims, self.volume.affine)

    # -- blend mode and crop ------------------------------------------------------------------
    def _set_projection_state(self, projection: Projection | None) -> None:
        from ..windowing import default_window
        projection = projection or Projection()
        if projection.is_projection and projection.window is None:
            from dataclasses import replace
            projection = replace(projection, window=default_window(self.volume))
        self.projection = projection
        self._classification = None

    @property
    def classification(self):
        """The TF that decides which blocks are visible: the TF itself for compositing, the
        projection's stand-in (:func:`mrviewer.projection.classification_tf`) otherwise."""
        if not self.projection.is_projection:
            return self.tf
        if self._classification is None:
            self._classification = classification(self.projection, self.tf, self.volume.value_range)
        return self._classification

    def crop_mask(self) -> np.ndarray:
        """Blocks that meet the crop box (:func:`mrviewer.crop.block_mask`), (nbz, nby, nbx) bool."""
        return block_mask(self.crop, self.model, self.dims, self.block_size,
                          block_grid(self.volume.voxels.shape, self.block_size))

    def set_projection(self, projection: Projection | None) -> None:
        """Change the blend mode (and window): block visibility and skipping follow."""
        self._set_projection_state(projection)
        self._upload_index()

    def set_crop(self, crop: CropBox | None) -> None:
        """Change the crop box (None: none); blocks outside it become invisible."""
        self.crop = crop
        self._upload_index()

    def blend_uniforms(self) -> dict:
        """The ray caster's uniforms of the blend mode and the crop."""
        pr = self.projection
        span = max(self.vmax - self.vmin, 1e-30)
        win = pr.window
        lo_hi = ((win.lo - self.vmin) / span, (win.hi - self.vmin) / span) if win is not None else (0.0, 1.0)
        crop = self.crop.crop_from_tex(self.model) if self.crop is not None else np.eye(4)
        return {"u_blend": pr.code, "u_window": tuple(float(v) for v in lo_hi),
                "u_projection_tf": pr.colors == "tf", "u_crop": self.crop is not None,
                "u_crop_from_tex": np.asarray(crop, np.float32).T.tobytes()}

    # -- textures ---------------------------------------------------------------------------
    def _texture3d(self, arr_zyx: np.ndarray, components: int, dtype: str, linear: bool):
        z, y, x = arr_zyx.shape[:3]
        # the array itself through the buffer protocol: no bytes copy of a (budget-sized) atlas
        tex = self.ctx.texture3d((x, y, z), components, np.ascontiguousarray(arr_zyx), dtype=dtype)
        import moderngl
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR) if linear else (moderngl.NEAREST, moderngl.NEAREST)
        tex.repeat_x = tex.repeat_y = tex.repeat_z = False
        return tex

    def _mean_texels(self, means: np.ndarray) -> np.ndarray:
        """Block means as 16-bit normalized texel values (what the volume texture would return
        for them, times 65535), for the .x of invisible index entries."""
        _, _, top, exact = self.encoding
        span = top if exact else max(self.vmax - self.vmin, 1e-30)
        norm = (means.astype(np.float64) - self.vmin) / span
        return np.rint(norm * 65535.0).clip(0, 65535).astype(np.uint16)

    def full_texture(self):
        """The whole volume as one 3-D texture (uploaded on first use)."""
        if self._full is None:
            if not self.volume.in_memory and self.volume.nbytes > (1 << 30):
                raise InputError(f"{self.volume.source}: mode full uploads the whole volume "
                                 f"({self.volume.nbytes / 2**30:.1f} GiB, read lazily); use --mode nb or --mode ii")
            if max(self.dims) > self.max_texture:
                raise InputError(f"{self.volume.source}: {self.dims} exceeds this GPU's 3-D texture limit "
                                 f"({self.max_texture}); use --mode nb or --mode ii")
            data = encode(self.volume.voxels, self.vmin, self.vmax, self.encoding)
            self._full = self._texture3d(data, 1, self.encoding[0], linear=True)
        return self._full

    def _upload_tf(self) -> None:
        import moderngl
        lut = np.ascontiguousarray(self.tf.lut(self.vmin, self.vmax, LUT_SIZE), dtype=np.float32)
        if self._lut is None:
            self._lut = self.ctx.texture((LUT_SIZE, 1), 4, lut.tobytes(), dtype="f4")
            self._lut.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self._lut.repeat_x = self._lut.repeat_y = False
        else:
            self._lut.write(lut.tobytes())
        self._upload_index()

    def _upload_index(self) -> None:
        """Occupancy index (level 0 or invisible per block) for empty-space skipping."""
        if self._stats is None:
            self._stats = block_min_max(self.volume.voxels, self.block_size)
        bmin, bmax, bmean = self._stats
        vis = np.asarray(self.classification.visible(bmin, bmax), dtype=bool) & self.crop_mask().ravel()
        index = np.zeros((vis.size, 4), np.uint16)
        index[:, 3] = np.where(vis, 0, INDEX_INVISIBLE)
        self._set_index(index.reshape(*self.grid, 4), bmean.reshape(self.grid))

    def _set_index(self, index: np.ndarray, means: np.ndarray) -> None:
        """Upload the index; invisible entries carry their block's mean in .x (no atlas origin)
        and bit 15 of .w where the block is skippable whole (:mod:`mrviewer.preprocess.skipping`)."""
        if self._occupancy is not None:
            self._occupancy.release()
        index = index.copy()
        invisible = (index[..., 3] & 0xFF) == INDEX_INVISIBLE
        index[..., 0][invisible] = self._mean_texels(np.asarray(means).reshape(index.shape[:3])[invisible])
        if self._stats is not None and invisible.any():
            bmin, bmax, _ = self._stats
            index[..., 3][skippable_blocks(invisible, bmin, bmax, self.classification)] |= INDEX_SKIP_WHOLE
        self._occupancy = self._texture3d(index, 4, "u2", linear=False)

    def set_transfer_function(self, tf) -> None:
        self.tf = tf
        self._upload_tf()

    def preview_transfer_function(self, tf) -> None:
        """Render with ``tf`` at once, uploading only its lookup table (no re-packing).

        Block visibility, levels and empty-space skipping stay those of the last
        :meth:`set_transfer_function` until it is called again: blocks that ``tf`` makes visible
        are still skipped meanwhile (their interiors, or the whole block where the last TF's
        skip-whole flag is set), and where a ray does sample them (face shells) they take their
        mean. The viewer uses this while a TF control point is dragged on a volume whose
        re-packing is too slow to run on every mouse move.
        """
        self.tf = tf
        lut = np.ascontiguousarray(tf.lut(self.vmin, self.vmax, LUT_SIZE), dtype=np.float32)
        self._lut.write(lut.tobytes())

    def sampler_textures(self, mode: str) -> dict:
        if mode != "full":
            raise ValueError(f"{type(self).__name__} has only the 'full' mode; use MultiResolutionObject for {mode}")
        return {"u_volume": self.full_texture()}

    def bind(self, mode: str) -> dict:
        """Bind textures to units; returns the uniform values the ray caster must set."""
        units = {"u_index": self._occupancy, "u_tf": self._lut}
        units.update(self.sampler_textures(mode))
        values = {}
        for unit, (name, tex) in enumerate(units.items()):
            tex.use(location=unit)
            values[name] = unit
        nbz, nby, nbx = self.grid
        values.update(u_dims=tuple(float(d) for d in self.dims), u_grid=(nbx, nby, nbz),
                      u_block_size=float(self.block_size), u_block_delta0=0.5 / float(self.block_size),
                      u_value_scale=float(self.value_scale))
        values.update(self.blend_uniforms())
        return values

    def release(self) -> None:
        for name in ("_full", "_lut", "_occupancy"):
            t = getattr(self, name, None)
            if t is not None:
                t.release()
                setattr(self, name, None)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


class MultiResolutionObject(VolumeRenderObject):
    """The multi-resolution volume: pre-processing + atlas and index textures.

    Parameters
    ----------
    budget_mb : float
        Texture budget in MB of atlas voxel data (default 32).
    force_level : int, optional
        Every visible block at this level (tests; eq. 4.6 checks).
    levels : int or ndarray (n_blocks,), optional
        Explicit level per block for the visible blocks (tests, experiments).
    pack_invisible : bool
        With ``levels``: pack the invisible blocks too (no mean fall-back; eq. 4.6 tests).
    use_cache : bool
        Use the fingerprint cache for the pyramid.
    lod : {"thesis", "tf", "view"}, optional
        The LOD strategy (:mod:`mrviewer.preprocess.lod.strategy`); default ``view`` when a ``camera`` is
        given (the levels are chosen for it; :meth:`set_view` chooses them again), else ``tf``.
    lod_size : (int, int)
        The viewport the ``view`` strategy assumes (its aspect ratio frames the camera).
    incremental : bool
        Re-pack incrementally on TF / budget changes (:func:`mrviewer.preprocess.packing.repack`): blocks
        whose level is unchanged stay where they are, only the blocks whose visibility or level
        changed are packed and uploaded (``texture.write`` of their cells); the atlas keeps its
        shape while it fits the budget, else (and when the free cells do not suffice) a full
        re-pack. Off by default (then the atlas shape is always the LOD selection's).
    """

    mode_default = "ii"

    def __init__(self, ctx, volume, tf, camera: Camera | None = None, *, budget_mb: float = 32.0,
                 block_size: int = 16, use_cache: bool = True, force_level: int | None = None,
                 levels=None, pack_invisible: bool = False, progress: bool = True, incremental: bool = False,
                 lod: str | None = None, lod_size=(512, 512), projection: Projection | None = None,
                 crop: CropBox | None = None):
        from ..preprocess.lod.strategy import check_strategy, default_strategy
        # This class's own state first; the base's __init__ then sets the shared state and uploads
        # the textures, through the _upload_index below (which needs the pre-processing done).
        self.lod = check_strategy(lod or default_strategy(camera))
        self.lod_camera = camera
        self.lod_size = tuple(int(v) for v in lod_size)
        self._lod_memo = {}        # D, the cells' extinction and the floor of the current TF (lod.strategy.block_costs)
        self.incremental = incremental
        self.budget_mb = budget_mb
        self.force_level = force_level
        self.levels_override = levels
        self.pack_invisible = pack_invisible
        self.use_cache = use_cache
        self.progress = progress
        self._atlas = None
        # The LOD's classification and crop mask read these before the base's __init__ sets the rest.
        self.volume, self.block_size, self.tf, self.crop = volume, block_size, tf, crop
        self._set_projection_state(projection)
        #: The pre-processing result; ``_written``: the block ids the last incremental re-pack wrote
        #: (only those are uploaded); ``last_repack``: what it did (incremental, blocks written,
        #: LOD + pack and upload seconds).
        self.pre, self._written, self.last_repack = update(None, volume, self.classification, budget_mb,
                                                           **self._update_args(volume, block_size,
                                                                               max_texture_size(ctx)))
        p = self.pre.pyramid
        super().__init__(ctx, volume, tf, camera, block_size=block_size, block_stats=(p.bmin, p.bmax, p.bmean),
                         projection=self.projection, crop=crop)

    @property
    def report(self):
        return self.pre.report

    def _update_args(self, volume, block_size: int, max_texture: int) -> dict:
        return dict(incremental=self.incremental, lod=self.lod, view=self._lod_view(volume), memo=self._lod_memo,
                    projection=self.projection, region=self.crop_mask().ravel(),
                    block_size=block_size, max_texture=max_texture, force_level=self.force_level,
                    levels=self.levels_override, pack_invisible=self.pack_invisible, use_cache=self.use_cache,
                    progress=self.progress)

    def _repack(self) -> None:
        """The pre-processing again after a TF, budget or view change (:func:`mrviewer.preprocess.pipeline.update`)."""
        self.pre, self._written, self.last_repack = update(
            self.pre, self.volume, self.classification, self.budget_mb,
            **self._update_args(self.volume, self.block_size, self.max_texture))

    def _lod_view(self, volume):
        """The View the ``view`` strategy chooses for (None for the other strategies)."""
        if self.lod != "view":
            return None
        from ..preprocess.lod.strategy import View
        camera = self.lod_camera if self.lod_camera is not None else Camera()
        return View(camera, model_matrix(volume.shape_xyz, volume.affine), self.lod_size)

    def set_view(self, camera: Camera, size=None) -> None:
        """Choose the ``view`` LOD again for ``camera`` (and viewport ``size``) and re-pack (incrementally
        where the object is incremental); nothing to do for the other strategies."""
        self.lod_camera = camera
        if size is not None:
            self.lod_size = tuple(int(v) for v in size)
        if self.lod == "view":
            self._repack()
            self._upload_index()

    def _upload_index(self) -> None:
        if self.pre is None or self.pre.report is None:
            return
        import time
        t0 = time.perf_counter()
        atlas = self.pre.atlas
        written, self._written = self._written, None
        if written is not None and self._atlas is not None and tuple(self._atlas.size) == atlas.shape_xyz:
            bs = atlas.block_size
            Z, Y, X = atlas.data.shape
            origin = atlas.index.reshape(-1, 4)[:, :3].astype(np.int64)
            lv = atlas.levels.astype(np.int64)
            for level in np.unique(lv[written]):           # only the cells of the blocks written
                ids = written[lv[written] == level]
                s = bs >> int(level)
                o = origin[ids]
                a6 = atlas.data.reshape(Z // s, s, Y // s, s, X // s, s)
                blocks = encode(a6[o[:, 2] // s, :, o[:, 1] // s, :, o[:, 0] // s, :], self.vmin, self.vmax,
                                self.encoding)
                for k in range(len(ids)):
                    self._atlas.write(np.ascontiguousarray(blocks[k]).tobytes(),
                                      viewport=(int(o[k, 0]), int(o[k, 1]), int(o[k, 2]), s, s, s))
        else:
            if self._atlas is not None:
                self._atlas.release()
            self._atlas = self._texture3d(encode(atlas.data, self.vmin, self.vmax, self.encoding), 1,
                                          self.encoding[0], linear=True)
        self._set_index(atlas.index, atlas.means)
        self.last_repack["upload_s"] = time.perf_counter() - t0

    def set_transfer_function(self, tf) -> None:
        self.tf = tf
        self._repack()
        self._upload_tf()

    def set_projection(self, projection: Projection | None) -> None:
        """Change the blend mode (and window) and choose the LOD again for it."""
        self._set_projection_state(projection)
        self._repack()
        self._upload_index()

    def set_crop(self, crop: CropBox | None) -> None:
        """Change the crop box and choose the LOD again: blocks outside it take no budget."""
        self.crop = crop
        self._repack()
        self._upload_index()

    def set_budget(self, budget_mb: float) -> None:
        self.budget_mb = budget_mb
        self._repack()
        self._upload_index()

    def sampler_textures(self, mode: str) -> dict:
        if mode == "full":
            return {"u_volume": self.full_texture()}
        if mode in ("nb", "ii"):
            return {"u_atlas": self._atlas}
        raise ValueError(f"unknown mode {mode!r}")

    def bind(self, mode: str) -> dict:
        values = super().bind(mode)
        x, y, z = self.pre.atlas.shape_xyz
        values["u_atlas_inv"] = (1.0 / x, 1.0 / y, 1.0 / z)
        return values

    def release(self) -> None:
        if self._atlas is not None:
            self._atlas.release()
            self._atlas = None
        super().release()
