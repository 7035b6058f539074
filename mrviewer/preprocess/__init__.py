"""The pre-processing pipeline: once per volume and transfer function, on the CPU.

The package owns the CPU side of the volume: the pyramid, its cache and the LOD state
(:class:`~mrviewer.preprocess.lod_state.LodState`, the one holder of the levels, the atlas and the index);
it never imports :mod:`mrviewer.cli`, :mod:`mrviewer.render`, :mod:`mrviewer.viewer` or
:mod:`mrviewer.reference` (tests/test_layering.py).

Volume -> blocks and their pyramids (:mod:`.blocking`; cached by :mod:`.cache`, the entry format
in :mod:`.cache_entry`) -> a level of detail per block under the texture budget (:mod:`.lod`)
-> the packed atlas and its index (:mod:`.packing`, the format in :mod:`.atlas_format`; the
blocks skippable whole in :mod:`.skipping`). :mod:`.pipeline` runs it end to end and holds the
re-pack policy after a TF, budget or view change. The result goes to the GPU through
:mod:`mrviewer.render`.
"""
