"""The viewer's clinical controls of the 3-D view: blend mode, crop box, jitter and the live TF shift.

:class:`SceneControls` owns the blend mode picked, the crop sliders' positions, the jitter switch
and the state of a ctrl-drag; what they change in the LOD state goes through the render object's
setters, and the repacker is told (:meth:`mrviewer.viewer.refinement.Repacker.applied`), which owns
the versions the cached images are keyed on.

* **Blend mode** (key ``b`` cycles, or the panel's radio buttons): compositing, MIP, MinIP or the
  average (:mod:`mrviewer.projection`); a projection is grey through the volume's default window.
  The LOD is chosen again for the mode (:meth:`MultiResolutionObject.set_projection`).
* **Crop box**: six sliders, fractions of the patient bounding box per LPS axis (0 = right,
  anterior, inferior), and a reset (key ``c``). Blocks outside take no budget; the LOD is chosen
  again when a slider is released.
* **Jitter** (key ``j``): the per-pixel ray-start offset against wood-grain rings, on by default.
* **TF shift / scale** (ctrl + left drag in the 3-D view; Slicer's "Shift"): horizontal moves
  every TF point by a share of the TF editor's value range (window/level's level for the projections), vertical
  widens or narrows the ramps (the window's width). While dragging only the TF table (or the
  window's uniforms) changes; the LOD is chosen again when the drag is released.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..crop import CropBox
from ..modes import Blend
from ..projection import Projection

#: Share of the TF editor's value range (the voxels' 0.1 to 99.9 percentiles) one pixel of horizontal
#: ctrl-drag shifts the TF by.
SHIFT_PER_PX = 1.0 / 600.0
#: Vertical ctrl-drag: the TF's ramps widen by exp(dy / SCALE_PX) (up: narrower).
SCALE_PX = 200.0
AXES = ("R-L", "A-P", "I-S")


class SceneControls:
    """Blend mode, crop box, jitter and the TF drag of a :class:`mrviewer.viewer.app.Viewer`."""

    def __init__(self, viewer, *, blend: Blend = Blend.COMPOSITE, crop: CropBox | None = None, jitter: bool = True):
        self.v = viewer
        self.jitter = bool(jitter)
        self.crop_lo = [0.0, 0.0, 0.0]
        self.crop_hi = [1.0, 1.0, 1.0]
        self._tf_drag = None            # (base tf, base window, accumulated dx, dy) while ctrl-dragging
        if crop is not None:
            from ..crop import patient_bounds
            lo, hi = patient_bounds(viewer.obj.model)
            span = hi - lo
            self.crop_lo = [float(v) for v in np.clip((np.array(crop.lo) - lo) / span, 0, 1)]
            self.crop_hi = [float(v) for v in np.clip((np.array(crop.hi) - lo) / span, 0, 1)]
        self.blend = Blend.parse(blend)

    # -- changes that re-pack --------------------------------------------------------------------
    def _changed(self, what: str, seconds: float) -> None:
        """A change of the LOD state was uploaded: the repacker moves its versions (it owns them)."""
        self.v.repacker.applied(what, seconds)
        self.v.touch()
        self.v.status(f"{what} ({seconds * 1000:.0f} ms)")

    def set_blend(self, blend: Blend | str) -> None:
        import time
        blend = Blend.parse(blend)
        t0 = time.perf_counter()
        self.blend = blend
        self.v.obj.set_projection(Projection(blend) if blend.is_projection else None)
        self._changed(f"blend {blend}" + (f", {self.v.obj.projection.window.describe()}"
                                          if self.v.obj.projection.is_projection else ""),
                      time.perf_counter() - t0)

    def cycle_blend(self) -> None:
        self.set_blend(self.blend.next())

    def crop_box(self) -> CropBox | None:
        """The sliders' box, None when it is the whole volume."""
        if self.crop_lo == [0.0, 0.0, 0.0] and self.crop_hi == [1.0, 1.0, 1.0]:
            return None
        return CropBox.from_fractions(self.v.obj.model, self.crop_lo, self.crop_hi)

    def set_crop(self, lo, hi) -> None:
        """Crop to fractions ``lo``..``hi`` (per LPS axis) and choose the LOD again."""
        import time
        lo = [float(min(max(x, 0.0), 1.0)) for x in lo]
        hi = [float(min(max(x, 0.0), 1.0)) for x in hi]
        for k in range(3):                       # keep at least 2 % of each axis
            if hi[k] - lo[k] < 0.02:
                hi[k] = min(1.0, lo[k] + 0.02)
                lo[k] = hi[k] - 0.02
        self.crop_lo, self.crop_hi = lo, hi
        t0 = time.perf_counter()
        box = self.crop_box()
        self.v.obj.set_crop(box)
        self._changed(box.describe() if box is not None else "crop reset", time.perf_counter() - t0)

    def reset_crop(self) -> None:
        self.set_crop((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))

    def set_jitter(self, on: bool) -> None:
        self.jitter = bool(on)
        self.v.status("jitter " + ("on" if on else "off"))

    # -- the live TF / window drag -----------------------------------------------------------------
    def begin_tf_drag(self) -> None:
        self._tf_drag = [self.v.tf, self.v.obj.projection.window, 0.0, 0.0]

    @property
    def tf_dragging(self) -> bool:
        return self._tf_drag is not None

    def _shift_scale(self) -> tuple[float, float]:
        base, window, dx, dy = self._tf_drag
        lo, hi = self.v.canvas.lo, self.v.canvas.hi      # the TF editor's range: where the voxels are
        return dx * SHIFT_PER_PX * (hi - lo), float(np.exp(dy / SCALE_PX))

    def drag_tf(self, dx: float, dy: float) -> None:
        """A ctrl-drag move: the TF (or the projection's window) previewed, no re-LOD yet."""
        self._tf_drag[2] += dx
        self._tf_drag[3] += dy
        base, window, _, _ = self._tf_drag
        shift, scale = self._shift_scale()
        obj = self.v.obj
        if obj.projection.is_projection:
            obj.preview_projection(replace(obj.projection, window=window.shifted(shift, scale)))
            self.v.repacker.previewed()
            self.v.touch()
        else:
            self.v.apply_tf(base.shifted(shift, scale), final=False)
        self.v.status(f"TF shift {shift:+.4g}, scale {scale:.3g}")

    def end_tf_drag(self) -> None:
        """The drag released: the LOD is chosen again for the new TF (or window)."""
        if self._tf_drag is None:
            return
        base, window, _, _ = self._tf_drag
        shift, scale = self._shift_scale()
        self._tf_drag = None
        obj = self.v.obj
        if obj.projection.is_projection:
            import time
            t0 = time.perf_counter()
            obj.set_projection(replace(obj.projection, window=window.shifted(shift, scale)))
            self._changed(f"window {obj.projection.window.describe()}", time.perf_counter() - t0)
        else:
            self.v.apply_tf(base.shifted(shift, scale), final=True)

    # -- the panel section ---------------------------------------------------------------------------
    def panel_section(self) -> None:
        from imgui_bundle import imgui
        from .panel import radio_row, room_for_label
        imgui.separator_text("Blend, crop")
        radio_row(Blend.choices(), self.blend, self.set_blend)
        pr = self.v.obj.projection
        if pr.is_projection:
            imgui.text(f"window {pr.window.describe()} (ctrl+drag)")
        changed, on = imgui.checkbox("jitter", self.jitter)
        if changed:
            self.set_jitter(on)
        lo, hi = list(self.crop_lo), list(self.crop_hi)
        release = False
        for k, name in enumerate(AXES):
            room_for_label(f"{name} lo")
            _, lo[k] = imgui.slider_float(f"{name} lo", lo[k], 0.0, 1.0, "%.2f")
            release |= imgui.is_item_deactivated_after_edit()
            room_for_label(f"{name} hi")
            _, hi[k] = imgui.slider_float(f"{name} hi", hi[k], 0.0, 1.0, "%.2f")
            release |= imgui.is_item_deactivated_after_edit()
        if release:
            self.set_crop(lo, hi)
        else:                                    # show the sliders' positions; the LOD follows on release
            self.crop_lo, self.crop_hi = lo, hi
        if imgui.button("reset crop"):
            self.reset_crop()

    def state(self) -> dict:
        return {"blend": self.blend.value, "jitter": self.jitter, "crop": [self.crop_lo, self.crop_hi],
                "crop_box": None if self.v.obj.crop is None else [list(self.v.obj.crop.lo), list(self.v.obj.crop.hi)],
                "window": None if not self.v.obj.projection.is_projection else
                [self.v.obj.projection.window.level, self.v.obj.projection.window.width]}
