"""GL render objects: the textures a ray caster samples, uploaded from a LOD state.

The CPU side, :class:`mrviewer.preprocess.lod_state.LodState`, owns the volume, the TF, the budget,
the request and the pyramid, and makes each :class:`~mrviewer.preprocess.lod_state.LodChange`. The
objects here only upload what a change holds:

* :class:`VolumeRenderObject` -- the TF table, the index (block visibility and empty-space skipping)
  and the volume as one single-resolution 3-D texture (the traditional pipeline, the reference
  ``full`` mode);
* :class:`MultiResolutionObject` -- adds the packed atlas: uploaded whole, or only the cells of the
  blocks a change wrote (an incremental re-pack).

:meth:`VolumeRenderObject.apply` uploads a change (made on any thread; applied on the GL's).
The setters (``set_transfer_function``, ``set_budget``, ...) are the synchronous path: the state
makes the change, the object uploads it. :meth:`VolumeRenderObject.of` builds the state for a
context (its texture limit) and the object in one call. Both own their GL textures and free them in
:meth:`release` (also usable as context managers). The texel encoding is
:class:`mrviewer.preprocess.texels.TexelEncoding`'s.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..camera import Camera, model_matrix
from ..errors import InputError
from ..modes import LodStrategy, ProjectionColors, SamplingMode
from ..preprocess.lod.strategy import View
from ..preprocess.lod_state import LodChange, LodState
from ..preprocess.request import ONE_LEVEL, PreprocessRequest
from ..projection import Projection
from ..crop import CropBox

LUT_SIZE = 4096
#: Bytes of texels encoded and written at a time into a volume or atlas texture (:meth:`_encoded_texture3d`).
UPLOAD_SLAB_BYTES = 32 << 20


def max_texture_size(ctx) -> int:
    """GL_MAX_3D_TEXTURE_SIZE of the context (2048 where the driver does not say)."""
    return int(ctx.info.get("GL_MAX_3D_TEXTURE_SIZE", 2048))


class VolumeRenderObject:
    """The textures of one :class:`~mrviewer.preprocess.lod_state.LodState`: TF table, index, volume texture.

    Parameters
    ----------
    ctx : moderngl.Context
    state : LodState
        The CPU-side LOD state this object draws; its :attr:`~LodState.current` change is uploaded now.
    camera : Camera, optional
        The camera :meth:`mrviewer.render.raycast.RayCaster.render` uses when given none.
    """

    def __init__(self, ctx, state: LodState, camera: Camera | None = None):
        self.ctx = ctx
        self.state = state
        self.camera = camera or Camera()
        self.max_texture = max_texture_size(ctx)
        self._full = None
        self._lut = None
        self._occupancy = None
        self.change: LodChange | None = None
        self.apply(state.current)

    @classmethod
    def of(cls, ctx, volume, tf, request: PreprocessRequest | None = None, *, budget_mb: float = 32.0,
           camera: Camera | None = None, value_range=None, preview=None):
        """The LOD state of ``volume`` for this context (its ``GL_MAX_3D_TEXTURE_SIZE``), and the object.

        ``request`` and ``preview`` (the first picture from a store's coarse level) as for
        :class:`~mrviewer.preprocess.lod_state.LodState`. A ``camera`` with no ``request.view`` frames the
        ``view`` LOD too (unless another strategy is asked for).
        """
        request = cls._request(request or PreprocessRequest(), ctx)
        if camera is not None and request.view is None and request.strategy in (None, LodStrategy.VIEW) \
                and request.levels.atlas:
            request = replace(request, view=View.of(camera, volume))
        return cls(ctx, LodState(volume, tf, budget_mb, request, value_range=value_range, preview=preview), camera)

    @staticmethod
    def _request(request: PreprocessRequest, ctx) -> PreprocessRequest:
        """The base class draws the one-level case: no atlas."""
        return replace(request, levels=ONE_LEVEL)

    # -- what is drawn ------------------------------------------------------------------------
    @property
    def volume(self):
        return self.state.volume

    @property
    def block_size(self) -> int:
        return self.state.block_size

    @property
    def grid(self):
        return self.state.grid

    @property
    def encoding(self):
        return self.state.encoding

    @property
    def vmin(self) -> float:
        return self.state.encoding.vmin

    @property
    def vmax(self) -> float:
        return self.state.encoding.vmax

    @property
    def tf(self):
        """The TF of the uploaded table (a preview's, after :meth:`preview_transfer_function`)."""
        return self._tf

    @property
    def projection(self) -> Projection:
        return self.change.projection

    @property
    def crop(self) -> CropBox | None:
        return self.change.crop

    @property
    def dims(self) -> tuple[int, int, int]:
        return self.volume.shape_xyz

    @property
    def model(self) -> np.ndarray:
        return model_matrix(self.dims, self.volume.affine)

    def blend_uniforms(self) -> dict:
        """The ray caster's uniforms of the blend mode and the crop."""
        pr = self.projection
        span = max(self.vmax - self.vmin, 1e-30)
        win = pr.window
        lo_hi = ((win.lo - self.vmin) / span, (win.hi - self.vmin) / span) if win is not None else (0.0, 1.0)
        crop = self.crop.crop_from_tex(self.model) if self.crop is not None else np.eye(4)
        return {"u_blend": pr.code, "u_window": tuple(float(v) for v in lo_hi),
                "u_projection_tf": pr.colors is ProjectionColors.TF, "u_crop": self.crop is not None,
                "u_crop_from_tex": np.asarray(crop, np.float32).T.tobytes()}

    # -- uploads ------------------------------------------------------------------------------
    def apply(self, change: LodChange) -> None:
        """Upload ``change`` (the TF table, the index, and in a subclass the atlas); an older or the
        same version as the one on the GPU is ignored."""
        if self.change is not None and change.version <= self.change.version:
            return
        self._upload_tf(change.tf)
        self._upload(change)
        self._set_index(change.index)
        self.change = change

    def _upload(self, change: LodChange) -> None:
        """The subclass's textures of ``change`` (none here: the volume texture never changes)."""

    def _texture3d(self, arr_zyx: np.ndarray, components: int, dtype: str, linear: bool):
        z, y, x = arr_zyx.shape[:3]
        # the array itself through the buffer protocol: no bytes copy of a (budget-sized) atlas
        tex = self.ctx.texture3d((x, y, z), components, np.ascontiguousarray(arr_zyx), dtype=dtype)
        return self._sampling(tex, linear)

    @staticmethod
    def _sampling(tex, linear: bool):
        import moderngl
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR) if linear else (moderngl.NEAREST, moderngl.NEAREST)
        tex.repeat_x = tex.repeat_y = tex.repeat_z = False
        return tex

    def _encoded_texture3d(self, values_zyx):
        """The linear 1-component texture of ``self.encoding.encode(values_zyx)``, encoded and written
        :data:`UPLOAD_SLAB_BYTES` of z-slices at a time: no texel copy of the whole (budget-sized) atlas
        or volume beside it (issue 23: 256 MB of the 1024^3 snapshot's peak at --budget 256)."""
        enc = self.encoding
        z, y, x = values_zyx.shape
        tex = self.ctx.texture3d((x, y, z), 1, None, dtype=enc.gl_dtype)
        step = max(1, UPLOAD_SLAB_BYTES // max(1, y * x * np.dtype(enc.store).itemsize))
        for z0 in range(0, z, step):
            part = enc.encode(np.asarray(values_zyx[z0:z0 + step]))
            tex.write(np.ascontiguousarray(part), viewport=(0, 0, z0, x, y, part.shape[0]))
        return self._sampling(tex, linear=True)

    def full_texture(self):
        """The whole volume as one 3-D texture (uploaded on first use)."""
        if self._full is None:
            if not self.volume.in_memory and self.volume.nbytes > (1 << 30):
                raise InputError(f"{self.volume.source}: mode full uploads the whole volume "
                                 f"({self.volume.nbytes / 2**30:.1f} GiB, read lazily); use --mode nb or --mode ii")
            if max(self.dims) > self.max_texture:
                raise InputError(f"{self.volume.source}: {self.dims} exceeds this GPU's 3-D texture limit "
                                 f"({self.max_texture}); use --mode nb or --mode ii")
            self._full = self._encoded_texture3d(self.volume.voxels)
        return self._full

    def _upload_tf(self, tf) -> None:
        import moderngl
        self._tf = tf
        lut = np.ascontiguousarray(tf.lut(self.vmin, self.vmax, LUT_SIZE), dtype=np.float32)
        if self._lut is None:
            self._lut = self.ctx.texture((LUT_SIZE, 1), 4, lut.tobytes(), dtype="f4")
            self._lut.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self._lut.repeat_x = self._lut.repeat_y = False
        else:
            self._lut.write(lut.tobytes())

    def _set_index(self, index: np.ndarray) -> None:
        if self._occupancy is not None:
            self._occupancy.release()
        self._occupancy = self._texture3d(index, 4, "u2", linear=False)

    # -- the synchronous path: the state makes the change, the object uploads it ---------------
    def set_transfer_function(self, tf) -> None:
        self.apply(self.state.set_transfer_function(tf))

    def set_projection(self, projection: Projection | None) -> None:
        """Change the blend mode (and window): block visibility, skipping and the LOD follow."""
        self.apply(self.state.set_projection(projection))

    def set_crop(self, crop: CropBox | None) -> None:
        """Change the crop box (None: none); blocks outside it become invisible and take no budget."""
        self.apply(self.state.set_crop(crop))

    def preview_transfer_function(self, tf) -> None:
        """Render with ``tf`` at once, uploading only its lookup table (no re-packing).

        Block visibility, levels and empty-space skipping stay those of the last applied change
        until the next one: blocks that ``tf`` makes visible are still skipped meanwhile (their
        interiors, or the whole block where the last TF's skip-whole flag is set), and where a ray
        does sample them (face shells) they take their mean. The viewer uses this while a TF
        control point is dragged on a volume whose re-packing is too slow to run on every mouse move.
        """
        self._upload_tf(tf)

    def preview_projection(self, projection: Projection) -> None:
        """Draw with ``projection``'s window at once, no re-LOD: only the blend uniforms read it.

        The shown change is replaced by a copy with that projection at the same version, so the
        state's next change (the viewer's drag release) replaces it as usual; block visibility and
        the levels stay those of the last applied change meanwhile (as for
        :meth:`preview_transfer_function`)."""
        self.change = replace(self.change, projection=projection)

    # -- drawing ------------------------------------------------------------------------------
    def sampler_textures(self, mode: SamplingMode) -> dict:
        if SamplingMode.parse(mode).multiresolution:
            raise ValueError(f"{type(self).__name__} has only the 'full' mode; use MultiResolutionObject for {mode}")
        return {"u_volume": self.full_texture()}

    def bind(self, mode: SamplingMode) -> dict:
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
                      u_value_scale=float(self.encoding.value_scale))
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
    """The multi-resolution volume: the atlas and index textures of a LOD state's changes.

    Draws ``nb`` and ``ii`` from the atlas, and ``full`` from the volume texture (uploaded on
    first use). A change from an incremental re-pack (``request.incremental``,
    :func:`mrviewer.preprocess.packing.repack`) uploads only the cells of the blocks it wrote
    (``texture.write``) while the atlas keeps its shape; any other change uploads the atlas whole.
    """

    @staticmethod
    def _request(request: PreprocessRequest, ctx) -> PreprocessRequest:
        """The context's texture limit bounds the atlas."""
        return replace(request, max_texture=max_texture_size(ctx))

    def __init__(self, ctx, state: LodState, camera: Camera | None = None):
        if state.one_level:
            raise ValueError("MultiResolutionObject draws an atlas; a one-level (full) state is VolumeRenderObject's")
        self._atlas = None
        #: What the last applied change's re-pack did (incremental, blocks written, LOD + pack and upload seconds).
        self.last_repack = {}
        super().__init__(ctx, state, camera)

    @property
    def pre(self):
        """The pre-processing result on the GPU (the last applied change's)."""
        return self.change.pre

    @property
    def report(self):
        return self.change.report

    @property
    def lod(self):
        """The LOD strategy of the state (:class:`mrviewer.modes.LodStrategy`)."""
        return self.state.request.strategy

    @property
    def budget_mb(self) -> float:
        return self.state.budget_mb

    @property
    def incremental(self) -> bool:
        return self.state.incremental

    def _upload(self, change: LodChange) -> None:
        import time
        t0 = time.perf_counter()
        atlas = change.atlas
        written = change.written
        previous = self.change
        incremental = (written is not None and self._atlas is not None and previous is not None
                       and change.version == previous.version + 1 and tuple(self._atlas.size) == atlas.shape_xyz)
        if incremental:
            self._write_blocks(atlas, written)
        else:
            if self._atlas is not None:
                self._atlas.release()
            self._atlas = self._encoded_texture3d(atlas.data)
        self.last_repack = dict(change.info, upload_s=time.perf_counter() - t0)

    def _write_blocks(self, atlas, written: np.ndarray) -> None:
        """Write only the atlas cells of the blocks ``written``, one ``texture.write`` each."""
        bs = atlas.block_size
        Z, Y, X = atlas.data.shape
        origin = atlas.index.reshape(-1, 4)[:, :3].astype(np.int64)
        lv = atlas.levels.astype(np.int64)
        for level in np.unique(lv[written]):           # only the cells of the blocks written
            ids = written[lv[written] == level]
            s = bs >> int(level)
            o = origin[ids]
            a6 = atlas.data.reshape(Z // s, s, Y // s, s, X // s, s)
            blocks = self.encoding.encode(a6[o[:, 2] // s, :, o[:, 1] // s, :, o[:, 0] // s, :])
            for k in range(len(ids)):
                self._atlas.write(np.ascontiguousarray(blocks[k]).tobytes(),
                                  viewport=(int(o[k, 0]), int(o[k, 1]), int(o[k, 2]), s, s, s))

    def set_budget(self, budget_mb: float) -> None:
        self.apply(self.state.set_budget(budget_mb))

    def set_view(self, camera: Camera, size=None) -> None:
        """Choose the ``view`` LOD again for ``camera`` (and viewport ``size``, else the last view's)
        and re-pack (incrementally where the request is incremental); nothing to do for the other strategies."""
        last = self.state.request.view
        size = size if size is not None else (last.size if last is not None else (512, 512))
        self.apply(self.state.set_view(View.of(camera, self.volume, size)))

    def sampler_textures(self, mode: SamplingMode) -> dict:
        if SamplingMode.parse(mode).multiresolution:
            return {"u_atlas": self._atlas}
        return {"u_volume": self.full_texture()}

    def bind(self, mode: SamplingMode) -> dict:
        values = super().bind(mode)
        x, y, z = self.pre.atlas.shape_xyz
        values["u_atlas_inv"] = (1.0 / x, 1.0 / y, 1.0 / z)
        return values

    def release(self) -> None:
        if self._atlas is not None:
            self._atlas.release()
            self._atlas = None
        super().release()
