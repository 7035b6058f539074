"""mrviewer's benchmarks, run from the repository root as ``python -m benchmarks.NAME [options]``.

* ``run`` -- the benchmark in one run: thesis Tables 5.1 and 5.2, quality against budget, VTK beside;
* ``preprocess_bench`` -- blocking, pyramid, LOD, packing, peak memory, cached reload (Table 5.1);
* ``render_bench`` -- fps of nb, ii and full (Table 5.2);
* ``quality_bench`` -- NB and II against full over budgets 100 % .. 1 %;
* ``vtk_peer`` -- VTK's GPU ray cast mapper beside mrviewer; its parts, no main: ``vtk_scene`` (the
  volume, TF and camera as VTK's), ``peer_children`` (each renderer in its own process),
  ``peer_compare`` (the pictures and fps compared);
* ``compare`` -- render_bench of a base revision and of this tree in one run;
* ``backend_choice`` -- the fragment pass against the compute shader on this GL;
* ``identity_residual`` -- the eq. 4.6 identity's residual on this GL;
* ``ii_paths`` -- which II path each sample takes (a CPU emulation of the warps);
* ``lod_quality``, ``lod_ceiling``, ``lod_distortion_bench``, ``lod_visibility_bench``, ``relod_bench``
  -- the LOD strategies: image quality, an oracle's ceiling, the distortion table, the visibility
  weights, re-LOD on a settled view;
* ``blend_bench`` -- fps per blend mode (composite, MIP, MinIP, average) and jitter on/off, and the GL
  against the numpy reference;
* ``scale_bench``, ``scale_render`` -- volumes larger than memory: the phantom from OME-Zarr against in
  memory (times, peak RSS, a read pass), and its brick store built, opened and rendered at a budget;
* ``kernel_bench`` -- the compiled pre-processing kernels against their numpy reference, and their first call;
* ``view_lod_bench`` -- the view LOD from voxels in memory, several times in one process (first call, then warm);
* ``refine_frames`` -- the viewer's frame time while its LOD refines in the background, against settled;
* ``phantom`` -- the synthetic upper-body CT at any n^3;
* ``transport`` -- pack real volumes for a machine without ../shared;
* ``data`` -- the volumes by name (``chest``, ``head``, ``phantomN``, ``sample``), no main.

``python -m benchmarks.NAME -h`` lists each one's options. Results go to ``benchmarks/results/``.
"""
