"""mrviewer's volume, TF and camera as VTK's: the scene of the peer (:mod:`benchmarks.vtk_peer`).

A ``vtkImageData`` placed by the volume's affine, a ``vtkVolumeProperty`` from the control points
and shading parameters of a mrviewer :class:`~mrviewer.transfer.TransferFunction`, the camera
(eye, focal point, view-up, vertical view angle, clipping range) from
:meth:`mrviewer.camera.Camera.matrices`, and the picture read back from the window. Only
``vtkmodules`` sub-modules are imported, inside the functions: importing this module needs no VTK;
:func:`vtk_status` says whether VTK imports here. :func:`benchmarks.peer_children.child_vtk` renders
the scene.
"""
from __future__ import annotations

import importlib.util
import math

import numpy as np


def camera_params(cam: dict, dims_xyz, affine, size) -> dict:
    """mrviewer's camera as VTK needs it: eye, focal point, view-up, vertical view angle, clipping."""
    from mrviewer.camera import Camera, model_matrix
    c = Camera(azimuth=cam["azimuth"], elevation=cam["elevation"], zoom=cam.get("zoom", 1.0))
    model = model_matrix(dims_xyz, affine)
    w, h = size
    _, proj, _ = c.matrices(model, w, h)
    eye, target, up, _ = c.frame(model)
    return {"position": [float(v) for v in eye], "focal_point": [float(v) for v in target],
            "view_up": [float(v) for v in up], "view_angle": math.degrees(2 * math.atan(1.0 / proj[1, 1])),
            "clipping": [float(proj[2, 3] / (proj[2, 2] - 1)), float(proj[2, 3] / (proj[2, 2] + 1))]}


def vtk_status() -> dict:
    """Whether VTK (and PyVista) import here, with versions; no GL is touched."""
    st = {"vtk": None, "pyvista": None, "reason": None}
    if importlib.util.find_spec("vtkmodules") is None:
        st["reason"] = "vtk not available"
        return st
    try:
        from vtkmodules.vtkCommonCore import vtkVersion
        st["vtk"] = vtkVersion.GetVTKVersion()
    except Exception as exc:  # a broken or trimmed install
        st["reason"] = f"vtk not available ({type(exc).__name__}: {exc})"
        return st
    if importlib.util.find_spec("pyvista") is not None:
        try:
            import importlib.metadata as md
            st["pyvista"] = md.version("pyvista")
        except Exception:
            st["pyvista"] = "importable"
    return st


def _vtk_points(points: np.ndarray) -> list[tuple]:
    """Control points with repeated values nudged apart (VTK keeps one point per value)."""
    rows, last = [], None
    for row in np.asarray(points, float):
        v = float(row[0])
        if last is not None and v <= last:
            v = last + 1e-3
        rows.append((v, *[float(c) for c in row[1:]]))
        last = v
    return rows


def vtk_property(tf):
    """A vtkVolumeProperty with the TF's colour and opacity points and shading parameters."""
    from vtkmodules.vtkCommonDataModel import vtkPiecewiseFunction
    from vtkmodules.vtkRenderingCore import vtkColorTransferFunction, vtkVolumeProperty
    ctf = vtkColorTransferFunction()
    ctf.SetColorSpaceToRGB()
    for v, r, g, b in _vtk_points(tf.color):
        ctf.AddRGBPoint(v, r, g, b)
    otf = vtkPiecewiseFunction()
    for v, a in _vtk_points(tf.opacity):
        otf.AddPoint(v, a)
    prop = vtkVolumeProperty()
    prop.SetColor(ctf)
    prop.SetScalarOpacity(otf)
    prop.SetScalarOpacityUnitDistance(float(tf.unit_distance_mm))
    prop.SetInterpolationTypeToLinear()
    prop.SetAmbient(tf.ambient)
    prop.SetDiffuse(tf.diffuse)
    prop.SetSpecular(tf.specular)
    prop.SetSpecularPower(tf.specular_power)
    prop.SetDisableGradientOpacity(1)
    return prop, (ctf, otf)


def vtk_image(vol):
    """vtkImageData sharing the voxels (x fastest), placed by the volume's affine (LPS mm)."""
    from vtkmodules.util import numpy_support
    from vtkmodules.vtkCommonDataModel import vtkImageData
    nx, ny, nz = vol.shape_xyz
    img = vtkImageData()
    img.SetDimensions(nx, ny, nz)
    img.SetSpacing(*vol.spacing)
    a = np.asarray(vol.affine, float)
    img.SetOrigin(*a[:3, 3])
    rot = a[:3, :3] / np.array(vol.spacing)[None, :]
    if not np.allclose(rot, np.eye(3)):
        img.SetDirectionMatrix(*rot.ravel())
    flat = np.ascontiguousarray(vol.voxels).reshape(-1)
    arr = numpy_support.numpy_to_vtk(flat, deep=False)
    arr.SetName("values")
    img.GetPointData().SetScalars(arr)
    return img, flat          # keep ``flat`` alive as long as ``img``


def _gl_strings(text: str) -> dict:
    out = {}
    for line in text.splitlines():
        for key, name in (("OpenGL vendor string", "GL_VENDOR"), ("OpenGL renderer string", "GL_RENDERER"),
                          ("OpenGL version string", "GL_VERSION")):
            if line.strip().startswith(key):
                out[name] = line.split(":", 1)[1].strip()
    return out


def _set_vtk_camera(cam_obj, p: dict) -> None:
    cam_obj.SetPosition(*p["position"])
    cam_obj.SetFocalPoint(*p["focal_point"])
    cam_obj.SetViewUp(*p["view_up"])
    cam_obj.SetViewAngle(p["view_angle"])
    cam_obj.SetClippingRange(*p["clipping"])


def _readback(rw, size) -> np.ndarray:
    from vtkmodules.util import numpy_support
    from vtkmodules.vtkRenderingCore import vtkWindowToImageFilter
    w2i = vtkWindowToImageFilter()
    w2i.SetInput(rw)
    w2i.SetInputBufferTypeToRGB()
    w2i.ReadFrontBufferOff()
    w2i.Update()
    w, h = size
    a = numpy_support.vtk_to_numpy(w2i.GetOutput().GetPointData().GetScalars()).reshape(h, w, -1)
    return np.ascontiguousarray(a[::-1, :, :3]).astype(np.float32) / 255.0
