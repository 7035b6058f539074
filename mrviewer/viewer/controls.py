"""The viewer's controls: orbit and zoom speeds, the texture budget's range and the key help the
panel shows (its modes are :mod:`mrviewer.modes`'s, in their cycling order; the bindings are
:meth:`Viewer.on_unicode_char_entered <mrviewer.viewer.app.Viewer.on_unicode_char_entered>` and
``on_key_event``, :mod:`mrviewer.viewer.input`)."""

from ..modes import Blend, SamplingMode

DEG_PER_PX = 0.4          # orbit speed
ZOOM_PER_CLICK = 1.12     # wheel
BUDGET_MIN_MB, BUDGET_MAX_MB = 0.25, 4096.0

KEY_HELP = [
    ("left drag", "rotate (orbit about the volume centre)"),
    ("right/middle drag, shift+left", "pan"),
    ("wheel", "zoom"),
    ("arrows", "rotate by 5 degrees"),
    ("1 / 2 / 3, m", f"mode {' / '.join(SamplingMode.choices())}, cycle"),
    ("p / P, PgDn / PgUp", "next / previous preset"),
    ("+ / -", "texture budget x2 / /2 (re-pack)"),
    ("l", "shading on/off"),
    ("b", f"blend mode: {', '.join(Blend.choices())}"),
    ("ctrl+left drag", "TF shift (horizontal) / scale (vertical); window/level for projections"),
    ("c / j", "reset the crop box / jitter on/off"),
    ("i", "interaction LOD on/off"),
    ("o", "orientation labels (L/R, A/P, S/I) on/off"),
    ("x", "MPR slices (axial, coronal, sagittal) on/off"),
    ("r", "reset view"),
    ("s / S", "save the volume / the whole window as PNG"),
    ("h", "hide/show the panel"),
    ("q, Esc", "quit"),
]
