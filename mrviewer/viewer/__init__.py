"""The desktop viewer, ``mrviewer view [PATH]``: a moderngl-window window with an imgui panel.

The volume is drawn by the same :class:`~mrviewer.render.raycast.RayCaster` as the snapshots
(:meth:`RayCaster.draw` into the viewer's own colour targets, then one textured pass into the
window), next to a fixed panel on the right (Dear ImGui through imgui-bundle and
``moderngl_window.integrations.imgui_bundle``). Either backend draws: ``--backend auto`` (the
default) is :func:`mrviewer.render.raycast.choose_backend`'s pick on the window's GL, the GLSL 4.3
compute shader (cast into an image, then copied into the target) on a GPU, the GLSL 3.3 fragment
pass on llvmpipe or GL < 4.3; the window asks for GL 4.3 where compute may run, else 3.3, and
the panel says which backend runs.

The rendering policy (interaction LOD: cheap frames while the user interacts, the refined image
in strips once the view settles) and re-packing (incremental, on TF, budget and view changes)
are described in :mod:`mrviewer.viewer.refinement`.

Every input goes through the handlers the window calls (``on_mouse_press_event``, ...,
``on_unicode_char_entered``) or the actions they call (``set_preset``, ``set_mode``, ...). The
``--script FILE`` option (JSON list of actions, see :class:`Script`) drives the same handlers,
for tests and demos.

The viewer starts from one :class:`ViewerOptions` (:mod:`~mrviewer.viewer.options`), which
``mrviewer view`` builds once, after checking the display (:func:`check_display`) and loading the
``--script`` (:meth:`Script.load`), before it reads the volume. The modes are
:mod:`mrviewer.modes`'s types (:class:`~mrviewer.modes.SamplingMode`, cycled by "m";
:class:`~mrviewer.modes.Blend`, cycled by "b"; :class:`~mrviewer.modes.Backend`).

The modules, and what each owns:

* :mod:`~mrviewer.viewer.options`: :class:`ViewerOptions`, the start-up settings (immutable);
* :mod:`~mrviewer.viewer.app`: :class:`Viewer` (the state the user changes: mode, step, shading,
  budget, camera, TF; its actions, the frame loop, screenshots) and :func:`run_viewer`;
* :mod:`~mrviewer.viewer.input`: the window's event handlers and the key bindings (a mixin of the Viewer);
* :mod:`~mrviewer.viewer.refinement`: the cached image and its refinement (``Refiner``), re-packing,
  re-LOD and the versions the cached images are keyed on (``Repacker``);
* :mod:`~mrviewer.viewer.scene`: the blend mode, crop box, jitter and the TF's ctrl-drag;
* :mod:`~mrviewer.viewer.panel`: the side panel and its layout helpers;
* :mod:`~mrviewer.viewer.tf_editor`: the TF editor's model (control points) and canvas;
* :mod:`~mrviewer.viewer.mpr_panes`: the MPR slices, their cursor, window and textures;
* :mod:`~mrviewer.viewer.orientation_overlay`: the L/R, A/P, S/I labels;
* :mod:`~mrviewer.viewer.script`: :class:`Script`, the ``--script`` actions;
* :mod:`~mrviewer.viewer.window`: the display check, opening the window, imgui's input, the image
  pass, X11 details;
* :mod:`~mrviewer.viewer.screenshots`: where screenshots go and their pixels;
* :mod:`~mrviewer.viewer.controls`: orbit and zoom speeds, budget range, the key help.
"""
from .app import Viewer, run_viewer
from .controls import BUDGET_MAX_MB, BUDGET_MIN_MB, DEG_PER_PX, KEY_HELP, ZOOM_PER_CLICK
from .options import ViewerOptions
from .panel import imgui_overflow
from .refinement import FAST_REPACK_S
from .script import Script
from .window import NO_DISPLAY, check_display, open_window, window_gl_versions

__all__ = ["BUDGET_MAX_MB", "BUDGET_MIN_MB", "DEG_PER_PX", "FAST_REPACK_S", "KEY_HELP", "NO_DISPLAY",
           "ZOOM_PER_CLICK", "Script", "Viewer", "ViewerOptions", "check_display", "imgui_overflow", "open_window",
           "run_viewer", "window_gl_versions"]
