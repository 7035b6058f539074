"""The viewer's start-up settings, :class:`ViewerOptions`: what ``mrviewer view`` asks for, in one
immutable value.

It owns nothing that changes while the viewer runs: it is the *start* (the first sampling mode,
budget, blend mode, crop box, camera...), which the :class:`~mrviewer.viewer.app.Viewer` and its
pieces copy into the state they own. The CLI (:func:`mrviewer.cli.commands.cmd_view`) builds it
once from the parsed arguments, after its own checks (the display, the ``--script`` file), and
hands it to :func:`~mrviewer.viewer.app.run_viewer`; the Python API builds it the same way. The
modes are :mod:`mrviewer.modes`'s types: a string is parsed here, and a wrong one is an
:class:`~mrviewer.errors.InputError` naming the choices.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..camera import Camera
from ..crop import CropBox
from ..errors import InputError
from ..modes import Backend, LodStrategy, SamplingMode
from ..projection import Projection
from .script import Script


@dataclass(frozen=True)
class ViewerOptions:
    """How ``mrviewer view`` starts (see the module docstring).

    * ``mode``: the sampling of the refined image (None: :func:`mrviewer.render.gpu_memory.default_mode`,
      ``full`` for a volume that fits the budget whole, else ``ii``); ``budget_mb`` (MB, or ``"auto"``: what the GPU can
      spare, :func:`mrviewer.render.gpu_memory.resolve_budget`), ``block_size``, ``use_cache``,
      ``lod`` (None: :meth:`mrviewer.modes.LodStrategy.default`, ``view`` for the viewer's camera):
      the pre-processing (:class:`mrviewer.preprocess.request.PreprocessRequest`);
    * ``projection`` (None: compositing), ``crop`` (None: the whole volume): the blend mode and
      the crop box the LOD is first chosen for;
    * ``step``, ``shading``, ``jitter``, ``background``: the ray caster's settings; ``backend``:
      its program (``auto``: :func:`mrviewer.render.raycast.choose_backend`'s pick on the window's GL);
    * ``camera``: the home view (key ``r`` goes back to it); ``interaction_lod``: cheap frames while
      the user drags (:mod:`mrviewer.viewer.refinement`);
    * ``size``: the window's, in logical pixels; ``mpr_window``: ``(width, level)`` of the MPR
      slices, either None for the volume's default window's;
    * ``screenshot_dir``: where relative screenshot paths go; ``script``: the loaded ``--script``.
    """

    mode: SamplingMode | None = None
    budget_mb: float | str = "auto"
    block_size: int = 16
    use_cache: bool = True
    lod: LodStrategy | None = None
    projection: Projection | None = None
    crop: CropBox | None = None
    step: float = 0.5
    shading: bool = True
    jitter: bool = True
    background: tuple[float, float, float, float] = (0.10, 0.10, 0.12, 1.0)
    backend: Backend = Backend.AUTO
    camera: Camera = field(default_factory=Camera)
    interaction_lod: bool = True
    size: tuple[int, int] = (1280, 800)
    mpr_window: tuple[float | None, float | None] = (None, None)
    screenshot_dir: Path = Path(".")
    script: Script | None = None

    def __post_init__(self):
        try:
            fixed = {"mode": None if self.mode is None else SamplingMode.parse(self.mode),
                     "backend": Backend.parse(self.backend),
                     "lod": None if self.lod is None else LodStrategy.parse(self.lod)}
        except ValueError as exc:
            raise InputError(str(exc)) from None
        budget = self.budget_mb if self.budget_mb == "auto" else float(self.budget_mb)
        fixed.update(budget_mb=budget, block_size=int(self.block_size), step=float(self.step),
                     background=tuple(float(c) for c in self.background),
                     size=tuple(int(v) for v in self.size), screenshot_dir=Path(self.screenshot_dir))
        for name, value in fixed.items():
            object.__setattr__(self, name, value)
