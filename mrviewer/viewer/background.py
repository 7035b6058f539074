"""The viewer's first picture and its refinement in the background.

:class:`BackgroundLod` owns the worker thread that computes a change of the viewer's LOD state
(:class:`mrviewer.preprocess.lod_state.LodState`) off the GL thread, and hands the finished
:class:`~mrviewer.preprocess.lod_state.LodChange` to the frame loop, which uploads it
(:meth:`mrviewer.render.volume_object.VolumeRenderObject.apply`). The viewer opens on what is cheap,
the thesis's LOD (block histograms only, no LOD statistics), and the view LOD's statistics and
levels are built here meanwhile; the picture refines in place when they are ready. A large store opens on its
own coarse level, then refines twice (:func:`next_refinement`). While a change
is under way the viewer holds back its own re-packs (they would wait for the state's lock on the
GL thread) and previews TF edits through the TF table alone.
"""
from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
import time


def next_refinement(state, final):
    """(what, compute) of the next background change of ``state`` towards the ``final`` strategy's LOD: from a store's
    preview, first the blocks the thesis's LOD keeps, read from the store's levels; then the volume's own pyramid
    and ``final``'s LOD (which drops the preview)."""
    what = "blocks from the store" if state.store_lod_next else f"{final} LOD"
    return what, lambda: state.set_strategy(final)


class BackgroundLod:
    """One change of a LOD state at a time, on a worker thread."""

    def __init__(self):
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="mrviewer-lod")
        self._future: Future | None = None
        self.what = ""                 # what is being computed, for the HUD
        self.started = 0.0
        self.last_seconds = None       # how long the last background change took
        self._deferred = None          # (what, compute) to start later (start_deferred)

    @property
    def busy(self) -> bool:
        return self._future is not None

    @property
    def pending(self) -> bool:
        """A change is deferred, not yet started."""
        return self._deferred is not None

    @property
    def holds_state(self) -> bool:
        """The LOD state is the worker's: a change under way or deferred (any other change would wait for it)."""
        return self.busy or self.pending

    def defer(self, what: str, compute) -> None:
        """Keep ``compute`` to start with :meth:`start_deferred` (the viewer: once the picture is on screen)."""
        self._deferred = (what, compute)

    def start_deferred(self) -> None:
        """Start the deferred change, if any and none is under way."""
        if self._deferred is not None and not self.busy:
            (what, compute), self._deferred = self._deferred, None
            self.start(what, compute)

    def start(self, what: str, compute) -> None:
        """Run ``compute()`` (returning a LodChange) on the worker thread."""
        if self.busy:
            raise RuntimeError("a background LOD change is already under way")
        self.what, self.started = what, time.perf_counter()
        self._future = self._pool.submit(compute)

    def progress(self) -> str:
        """The HUD's line while busy: what, and for how long."""
        return f"{self.what}: {time.perf_counter() - self.started:.1f} s" if self.busy else ""

    def poll(self):
        """The finished LodChange (once), or None while it runs or when nothing was started; an
        exception of the worker is raised here, on the caller's thread."""
        if self._future is None or not self._future.done():
            return None
        future, self._future = self._future, None
        self.last_seconds = time.perf_counter() - self.started
        return future.result()

    def wait(self, timeout: float | None = None):
        """Block until the change is ready (scripts and tests); returns it like :meth:`poll`."""
        if self._future is not None:
            self._future.exception(timeout=timeout)
        return self.poll()

    def shutdown(self) -> None:
        """Let a running change finish and stop the worker."""
        self._pool.shutdown(wait=True)
