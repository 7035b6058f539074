"""The real-time pipeline: the GPU ray caster over what the pre-processing packed.

The package owns the GL side: textures, programs and render targets; the LOD state they draw is
:mod:`mrviewer.preprocess.lod_state`'s.

:mod:`.volume_object` (``VolumeRenderObject``, ``MultiResolutionObject``: the volume, the atlas,
the index and the TF table as GL textures they own and release), :mod:`.raycast` (the
``RayCaster``: the GLSL 3.3 fragment pass or the GLSL 4.3 compute shader, one program per
sampling mode), :mod:`.shaders` (the GLSL files in ``glsl/`` and the include step that composes
them, the same files for both backends), :mod:`.context` (headless EGL contexts).
"""
