"""Orbit camera and the volume's geometry (conventions in docs/architecture.md).

Owns :class:`Camera`, the orbit's parameters (azimuth, elevation, zoom, pan, field of view) in a plain
dataclass that its holder changes (the viewer's, the snapshot's, the turntable's), and the matrices:
:func:`model_matrix` (texture -> patient LPS mm), :func:`look_at`, :func:`perspective`.

World space is patient space, LPS millimetres (+x left, +y posterior, +z superior). The
rendered box is the volume's voxel grid placed by its affine: texture coordinate p in
[0,1]^3 maps to voxel index ``p * dims - 0.5`` and on to world by the affine, so anisotropic
and oblique voxels keep their physical shape.

Azimuth 0, elevation 0 is the anterior view: the eye in front of the patient's face (-y),
looking posterior (+y), head (+z) up, the patient's left on the right of the image. Positive
azimuth moves the eye toward the patient's left, positive elevation toward the head. Zoom 1
fits the volume's bounding sphere to the viewport (the shorter side); perspective projection
with a 30 degree field of view.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def model_matrix(dims_xyz, affine) -> np.ndarray:
    """Texture coordinates (x, y, z in [0,1]) -> world (patient LPS mm), 4x4."""
    d = np.asarray(dims_xyz, dtype=np.float64)
    t = np.eye(4)
    t[:3, :3] = np.diag(d)
    t[:3, 3] = -0.5
    return np.asarray(affine, dtype=np.float64) @ t


def look_at(eye, target, up) -> np.ndarray:
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = r, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fovy_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / np.tan(np.radians(fovy_deg) / 2)
    m = np.zeros((4, 4))
    m[0, 0] = f / aspect
    m[1, 1] = f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


@dataclass
class Camera:
    """Orbit camera about the volume centre. Angles in degrees; pan in bounding-sphere radii."""

    azimuth: float = 0.0
    elevation: float = 0.0
    zoom: float = 1.0
    pan: tuple[float, float] = (0.0, 0.0)
    fov_deg: float = 30.0

    def frame(self, model: np.ndarray):
        """(eye, target, up, radius) in world space for a volume with this model matrix."""
        corners = np.array([[i, j, k, 1.0] for i in (0, 1) for j in (0, 1) for k in (0, 1)]) @ model.T
        center = (model @ np.array([0.5, 0.5, 0.5, 1.0]))[:3]
        radius = float(np.max(np.linalg.norm(corners[:, :3] - center, axis=1)))
        az, el = np.radians(self.azimuth), np.radians(self.elevation)
        back = np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])  # centre -> eye
        up = np.array([-np.sin(el) * np.sin(az), np.sin(el) * np.cos(az), np.cos(el)])
        right = np.cross(-back, up)
        target = center + radius * (self.pan[0] * right + self.pan[1] * up)
        dist = radius / np.sin(np.radians(self.fov_deg) / 2)
        return target + dist * back, target, up, radius

    def matrices(self, model: np.ndarray, width: int, height: int):
        """(view, projection, eye) for a viewport of ``width`` x ``height`` pixels."""
        eye, target, up, radius = self.frame(model)
        dist = float(np.linalg.norm(eye - target))
        aspect = width / height
        half = np.radians(self.fov_deg) / 2
        tan_v = np.tan(half) / max(self.zoom, 1e-6)
        if aspect < 1.0:           # fit the sphere to the narrower (horizontal) side
            tan_v /= aspect
        fovy = 2 * np.degrees(np.arctan(tan_v))
        near = max(dist - 1.05 * radius * (1 + np.hypot(*self.pan)), dist * 1e-3)
        far = dist + 1.05 * radius * (1 + np.hypot(*self.pan))
        return look_at(eye, target, up), perspective(fovy, aspect, near, far), eye
