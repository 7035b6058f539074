"""Every mode of mrviewer as a type, defined once: sampling, blend, backend, II corners, LOD strategy.

A leaf module (it imports nothing of mrviewer), like napari's ``StringEnum`` modes: each mode is
a :class:`StringEnum`, a ``str`` that compares equal to its value (``SamplingMode.II == "ii"``),
so the CLI's choices, the viewer's cycles, the GLSL file names and the tests' strings all come
from here, and each type answers what the code keeps asking about it:

* :class:`SamplingMode` -- ``full`` (one 3-D texture, hardware trilinear), ``nb`` (Nearest
  Block, thesis eq. 3.2) and ``ii`` (Interblock Interpolation, eq. 3.4-3.6): whether the mode
  samples the multi-resolution atlas, the cheap mode the viewer draws while the user drags,
  its GLSL file;
* :class:`Blend` -- compositing (eq. 2.5-2.6) and the three projections: the GLSL's ``u_blend``,
  whether it is a projection;
* :class:`Backend` -- ``auto``, the GLSL 3.3 ``fragment`` pass or the GLSL 4.3 ``compute``
  shader: the GL version a backend needs and its label;
* :class:`IICorners` -- the II shader's corner evaluation, sparse (CPUs) or dense (GPUs);
* :class:`Kernels` -- the pre-processing's hot loops: the ``numpy`` reference, the ``numba`` kernels on
  Python threads, or (the LOD statistics) on numba's own threads (``numba-prange``);
* :class:`LodStrategy` -- ``thesis``, ``tf`` and ``view`` (:mod:`mrviewer.preprocess.lod.strategy`):
  whether a strategy needs the LOD statistics or a camera, and :meth:`LodStrategy.default`, the one
  place the default strategy is decided.
"""
from __future__ import annotations

from enum import Enum


class StringEnum(str, Enum):
    """A ``str`` enum: equal to (and formatted as) its value; :meth:`parse` names the choices on a typo."""

    def __str__(self) -> str:
        return self.value

    @classmethod
    def parse(cls, value):
        """``value`` (a member or its string) as a member; ValueError naming the choices otherwise."""
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"unknown {cls.noun()} {value!r}; use one of {', '.join(cls.choices())}") from None

    @classmethod
    def choices(cls) -> tuple[str, ...]:
        """The values, in definition order (the CLI's ``choices``, the viewer's cycle)."""
        return tuple(m.value for m in cls)

    @classmethod
    def noun(cls) -> str:
        return cls.__name__

    def next(self, step: int = 1):
        """The member ``step`` places on, cyclically (the viewer's keys)."""
        members = list(type(self))
        return members[(members.index(self) + step) % len(members)]


class SamplingMode(StringEnum):
    """How the ray caster samples the volume."""

    NB = "nb"
    II = "ii"
    FULL = "full"

    @classmethod
    def noun(cls) -> str:
        return "mode"

    @property
    def multiresolution(self) -> bool:
        """True for the modes that sample the block atlas (``nb``, ``ii``); ``full`` samples the volume."""
        return self is not SamplingMode.FULL

    @property
    def interaction(self) -> "SamplingMode":
        """The cheap mode of the viewer's frames while the user drags: ``nb``, and ``full`` for ``full``."""
        return SamplingMode.FULL if self is SamplingMode.FULL else SamplingMode.NB

    @property
    def glsl_file(self) -> str:
        """The GLSL file that implements ``sample_block`` for this mode (``glsl/``)."""
        return f"sampling_{self.value}.glsl"


class Blend(StringEnum):
    """The blend mode: compositing through the TF, or a projection of one value per ray."""

    COMPOSITE = "composite"
    MIP = "mip"
    MINIP = "minip"
    AVERAGE = "average"

    @classmethod
    def noun(cls) -> str:
        return "blend mode"

    @property
    def is_projection(self) -> bool:
        return self is not Blend.COMPOSITE

    @property
    def is_extremum(self) -> bool:
        """MIP and MinIP: the ray keeps one extremum (their LOD cost is its loss)."""
        return self in (Blend.MIP, Blend.MINIP)

    @property
    def code(self) -> int:
        """The GLSL's ``u_blend``: the index in definition order."""
        return list(Blend).index(self)

    @classmethod
    def projections(cls) -> tuple["Blend", ...]:
        return tuple(m for m in cls if m.is_projection)


class ProjectionColors(StringEnum):
    """How a projection's value is shown: grey through the window, or the TF's colour."""

    GREY = "grey"
    TF = "tf"

    @classmethod
    def noun(cls) -> str:
        return "projection colours"


class Backend(StringEnum):
    """The ray caster's GL program: the GLSL 3.3 fragment pass or the GLSL 4.3 compute shader."""

    AUTO = "auto"
    FRAGMENT = "fragment"
    COMPUTE = "compute"

    @classmethod
    def noun(cls) -> str:
        return "backend"

    @property
    def gl_versions(self) -> tuple[tuple[int, int], ...]:
        """The GL versions a context for this backend is asked for, best first."""
        return {Backend.AUTO: ((4, 3), (3, 3)), Backend.COMPUTE: ((4, 3),), Backend.FRAGMENT: ((3, 3),)}[self]

    @property
    def version_code(self) -> int:
        """The least GL version (moderngl's ``version_code``) the backend runs on."""
        major, minor = self.gl_versions[-1]
        return 100 * major + 10 * minor

    @property
    def glsl(self) -> str:
        """``GLSL 4.3`` or ``GLSL 3.3`` (``auto`` stands for one of the two)."""
        if self is Backend.AUTO:
            raise ValueError("'auto' stands for fragment or compute: choose it first (render.raycast.choose_backend)")
        major, minor = self.gl_versions[0]
        return f"GLSL {major}.{minor}"

    @property
    def label(self) -> str:
        """``compute (GLSL 4.3)`` or ``fragment (GLSL 3.3)``."""
        return f"{self.value} ({self.glsl})"


class LodStrategy(StringEnum):
    """How the levels of detail are chosen under the budget (:mod:`mrviewer.preprocess.lod.strategy`)."""

    THESIS = "thesis"
    TF = "tf"
    VIEW = "view"

    @classmethod
    def noun(cls) -> str:
        return "LOD strategy"

    @property
    def needs_statistics(self) -> bool:
        """``tf`` and ``view`` read the LOD statistics; the thesis's LOD only the block histograms."""
        return self is not LodStrategy.THESIS

    @property
    def needs_view(self) -> bool:
        return self is LodStrategy.VIEW

    @classmethod
    def default(cls, has_camera: bool) -> "LodStrategy":
        """The one place the default is decided: ``view`` where a camera is known, else ``tf``."""
        return cls.VIEW if has_camera else cls.TF

    @classmethod
    def resolve(cls, strategy, has_camera: bool) -> "LodStrategy":
        """``strategy`` parsed, or :meth:`default` when it is None."""
        return cls.default(has_camera) if strategy is None else cls.parse(strategy)


class IICorners(StringEnum):
    """How the II shader evaluates a corner shell's eight blocks: ``sparse`` fetches only the
    corners with non-zero weight (best on SIMD CPUs: llvmpipe), ``dense`` all eight without
    branches (best on SIMT GPUs); ``auto`` picks by the GL renderer."""

    AUTO = "auto"
    SPARSE = "sparse"
    DENSE = "dense"

    @classmethod
    def noun(cls) -> str:
        return "ii_corners"

    @property
    def defines(self) -> tuple[str, ...]:
        """The GLSL preprocessor switches of this variant."""
        if self is IICorners.AUTO:
            raise ValueError("'auto' stands for sparse or dense: choose it first (render.raycast.RayCaster)")
        return ("II_DENSE",) if self is IICorners.DENSE else ()


class Kernels(StringEnum):
    """Which implementation of the pre-processing's hot loops runs (:mod:`mrviewer.preprocess.kernels`)."""

    NUMPY = "numpy"
    NUMBA = "numba"
    NUMBA_PRANGE = "numba-prange"

    @classmethod
    def noun(cls) -> str:
        return "kernels"

    @property
    def compiled(self) -> bool:
        """True for the numba kernels (the numpy code is their reference)."""
        return self is not Kernels.NUMPY
