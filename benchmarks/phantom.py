"""A deterministic synthetic CT-like phantom of the upper body, int16 HU, at any n^3.

The anatomy is defined in millimetres (patient LPS: +x left, +y posterior, +z superior, origin
at the volume centre) over a cube of ``fov_mm`` (360 mm, a chest CT's field of view) and sampled
at n^3 voxel centres, so a 512^3 and a 1024^3 phantom show the same body at 0.70 mm and 0.35 mm.
Every edge is partial-volume blended over two voxels (a signed distance in mm, linear ramp, like a
scanner's point spread), so surfaces shade smoothly at every resolution.

Structures (HU), painted in this order, later ones over earlier ones:

===========================  =====================================================================
air                          -1000 outside the body (noise clipped at -1024)
skin                         +40, 2.5 mm shell of an elliptic body cylinder (330 x 230 mm at the
                             chest, narrowing to a 120 x 110 mm neck above z = 130 mm)
subcutaneous fat             -100, 8-14 mm (thicker laterally and posteriorly)
body-wall muscle             +50, 12 mm; paraspinal muscles +50 (two 50 x 40 mm ellipses)
interior soft tissue         +30; mediastinal fat -90 (an ellipsoid around heart and vessels)
lungs                        -850 (noise sd 25), two ellipsoids 120 x 144 x 196 mm
lung vessels                 +40, a deterministic branching tree per lung (3 lobar trunks,
                             6 generations, radius 4.5 mm down to 0.6 mm; a few hundred segments)
airways                      trachea (r 9 mm) and main bronchi: air -1000 inside a +40 wall
heart                        myocardium +45; two chambers with contrast blood +300
great vessels (contrast)     aorta (ascending, arch, descending; r 12-14 mm) and pulmonary trunk
                             +300; inferior vena cava +150
abdominal organs             liver +60, spleen +45, kidneys +55 cortex / +35 medulla, stomach
                             +35 wall with a gas cap -1000
spine                        vertebral bodies (r 20 mm, 24 mm tall): 1.5 mm cortical shell
                             1300 HU around trabecular bone 300 HU (texture sd 60); discs +90;
                             neural arch 1000, spinal canal +30, transverse and spinous processes
                             800-900
ribs                         12 pairs in the body wall, descending 40 mm from back to front:
                             cortical 1200 around trabecular 300; costal cartilage +120 in front
sternum                      cortical 900 around trabecular 300
===========================  =====================================================================

Image noise: Gaussian, sd 10 HU everywhere (plus the texture above). Random numbers come from
``numpy.random.default_rng((seed, n, z))`` per slice, and the vessel tree from ``(seed, 7)``,
so the volume is bit-for-bit reproducible whatever the thread count.

Memory: generated slice by slice into the output array (or a ``numpy.memmap`` with ``out=``):
the temporaries are a few slices' worth, so a 1024^3 phantom (2 GiB) needs 2 GiB plus ~100 MB.

Usage::

    python -m benchmarks.phantom 512 -o phantom512.npy      # writes .npy, prints the time
    from benchmarks.phantom import phantom_volume; vol = phantom_volume(512)   # a mrviewer Volume
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

FOV_MM = 360.0
NOISE_SD = 10.0
EDGE = 2.0          # partial-volume ramp width, voxels (a CT's point spread)

# HU values
AIR, SKIN, FAT, MUSCLE, SOFT, MED_FAT = -1000.0, 40.0, -100.0, 50.0, 30.0, -90.0
LUNG, LUNG_VESSEL, MYOCARDIUM, CONTRAST, IVC = -850.0, 40.0, 45.0, 300.0, 150.0
LIVER, SPLEEN, KIDNEY_CORTEX, KIDNEY_MEDULLA, STOMACH = 60.0, 45.0, 55.0, 35.0, 35.0
CORTICAL_VERT, TRABECULAR, DISC, ARCH, CANAL, PROCESS = 1300.0, 300.0, 90.0, 1000.0, 30.0, 850.0
CORTICAL_RIB, CARTILAGE, CORTICAL_STERNUM = 1200.0, 120.0, 900.0

SKIN_T, MUSCLE_T = 2.5, 12.0
RIB_DEPTH = -(SKIN_T + 14.0 + MUSCLE_T * 0.5)    # rib centre line below the body surface (mm)


def _smoothstep(t):
    t = min(max(t, 0.0), 1.0)
    return t * t * (3 - 2 * t)


def body_shape(z: float) -> tuple[float, float, float]:
    """(semi-axis x, semi-axis y, centre y) of the body's elliptic cross-section at height z (mm)."""
    s = _smoothstep((z - 130.0) / 50.0)
    return 165.0 - 105.0 * s, 115.0 - 60.0 * s, 20.0 * s


# --------------------------------------------------------------------------------------------
# the deterministic scene: tubes (segments) and ellipsoids
# --------------------------------------------------------------------------------------------
# ellipsoids: (centre xyz, semi-axes xyz, HU)
ELLIPSOIDS_BEFORE_LUNGS = [((15.0, -25.0, 40.0), (75.0, 60.0, 95.0), MED_FAT)]
LUNGS = [((-78.0, 0.0, 58.0), (60.0, 72.0, 98.0)), ((78.0, 0.0, 58.0), (60.0, 72.0, 98.0))]
HEART = ((15.0, -30.0, 15.0), (55.0, 45.0, 50.0))
CHAMBERS = [((30.0, -28.0, 12.0), (24.0, 20.0, 28.0)), ((-5.0, -48.0, 18.0), (22.0, 16.0, 26.0))]
ORGANS = [((-50.0, -5.0, -45.0), (85.0, 75.0, 65.0), LIVER),
          ((75.0, 40.0, -40.0), (30.0, 35.0, 45.0), SPLEEN),
          ((-62.0, 55.0, -110.0), (25.0, 22.0, 50.0), KIDNEY_CORTEX),
          ((62.0, 55.0, -110.0), (25.0, 22.0, 50.0), KIDNEY_CORTEX),
          ((-62.0, 55.0, -110.0), (14.0, 12.0, 36.0), KIDNEY_MEDULLA),
          ((62.0, 55.0, -110.0), (14.0, 12.0, 36.0), KIDNEY_MEDULLA),
          ((55.0, -50.0, -20.0), (40.0, 35.0, 40.0), STOMACH)]
STOMACH_GAS = ((55.0, -50.0, -20.0), (36.0, 31.0, 36.0), 8.0)   # gas above z = cz + 8 mm

# tubes: polylines (points, radius, HU); airways are a wall + lumen pair
AORTA = ([(5.0, -35.0, 40.0), (5.0, -30.0, 100.0), (10.0, -8.0, 125.0), (22.0, 18.0, 120.0),
          (32.0, 18.0, 100.0), (32.0, 18.0, -180.0)], 13.0, CONTRAST)
PULMONARY = [([(-5.0, -48.0, 30.0), (0.0, -42.0, 70.0)], 12.0, CONTRAST),
             ([(0.0, -42.0, 70.0), (-42.0, -8.0, 62.0)], 8.0, CONTRAST),
             ([(0.0, -42.0, 70.0), (42.0, -8.0, 62.0)], 8.0, CONTRAST)]
IVC_TUBE = ([(-22.0, 20.0, -180.0), (-18.0, 10.0, 5.0)], 12.0, IVC)
AIRWAYS = [([(0.0, -15.0, 185.0), (0.0, -15.0, 95.0)], 9.0),
           ([(0.0, -15.0, 95.0), (-40.0, -5.0, 75.0), (-60.0, 0.0, 62.0)], 6.0),
           ([(0.0, -15.0, 95.0), (40.0, -5.0, 75.0), (60.0, 0.0, 62.0)], 6.0)]
AIRWAY_WALL = 1.5

SPINE_Y, SPINE_R, VERT_PERIOD, DISC_T = 45.0, 20.0, 30.0, 6.0


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return (v * math.cos(angle) + np.cross(axis, v) * math.sin(angle)
            + axis * np.dot(axis, v) * (1 - math.cos(angle)))


def _inside_ellipsoid(p, c, r, margin=0.92) -> bool:
    return float(np.sum(((np.asarray(p) - c) / r) ** 2)) < margin ** 2


def vessel_tree(seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Lung vessel segments (p0, p1, radius mm): 3 lobar trunks per lung, 6 generations, deterministic."""
    rng = np.random.default_rng((seed, 7))
    segs = []
    for (c, r) in LUNGS:
        c, r = np.array(c), np.array(r)
        sx = math.copysign(1.0, c[0])
        hilum = np.array([sx * 42.0, -8.0, 62.0])
        trunks = [np.array([0.35 * sx, 0.1, 1.0]), np.array([1.0 * sx, 0.15, 0.05]),
                  np.array([0.45 * sx, 0.25, -1.0])]
        stack = [(hilum, d / np.linalg.norm(d), 40.0, 4.5, 0) for d in trunks]
        while stack:
            p, d, length, rad, gen = stack.pop()
            q = p + d * length
            tries = 0
            while not _inside_ellipsoid(q, c, r) and tries < 4:
                length *= 0.6
                q = p + d * length
                tries += 1
            if not _inside_ellipsoid(q, c, r) and gen > 0:
                continue
            segs.append((p.copy(), q.copy(), rad))
            if gen >= 6:
                continue
            perp = np.cross(d, rng.normal(size=3))
            perp /= np.linalg.norm(perp)
            for sgn in (-1.0, 1.0):
                ang = sgn * math.radians(rng.uniform(25.0, 40.0))
                nd = _rotate(d, perp, ang)
                nd = _rotate(nd, d, rng.uniform(-0.6, 0.6))
                stack.append((q, nd / np.linalg.norm(nd), length * rng.uniform(0.72, 0.84), rad * 0.72, gen + 1))
    return segs


def _polyline_segments(points, radius):
    pts = [np.array(p, float) for p in points]
    return [(pts[i], pts[i + 1], radius) for i in range(len(pts) - 1)]


class _Scene:
    """Everything precomputed per phantom (segments with their z ranges)."""

    def __init__(self, seed: int):
        self.vessels = self._pack(vessel_tree(seed))
        tubes = _polyline_segments(*AORTA[:2])
        for pts, rad, _ in PULMONARY:
            tubes += _polyline_segments(pts, rad)
        self.contrast = self._pack(tubes)
        self.ivc = self._pack(_polyline_segments(*IVC_TUBE[:2]))
        aw = []
        for pts, rad in AIRWAYS:
            aw += _polyline_segments(pts, rad)
        self.airways_wall = self._pack([(a, b, r + AIRWAY_WALL) for a, b, r in aw])
        self.airways_lumen = self._pack(aw)

    @staticmethod
    def _pack(segs):
        if not segs:
            return (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
        p0 = np.array([s[0] for s in segs])
        p1 = np.array([s[1] for s in segs])
        r = np.array([s[2] for s in segs], float)
        return p0, p1, r


# --------------------------------------------------------------------------------------------
# painting helpers (2-D per slice; signed distances in mm, negative inside)
# --------------------------------------------------------------------------------------------
class _Slice:
    def __init__(self, v: np.ndarray, z: float, coords: np.ndarray, vox: float):
        self.v = v              # (n, n) float32, [y, x]
        self.z = z
        self.c = coords         # voxel-centre coordinates (mm), same along x and y
        self.vox = vox
        self.n = coords.size

    def window(self, x0, x1, y0, y1):
        """Index slices [y, x] covering [x0, x1] x [y0, y1] mm (or None when empty)."""
        c0, s = self.c[0], self.vox
        i0 = max(int(math.floor((x0 - c0) / s)), 0)
        i1 = min(int(math.ceil((x1 - c0) / s)) + 1, self.n)
        j0 = max(int(math.floor((y0 - c0) / s)), 0)
        j1 = min(int(math.ceil((y1 - c0) / s)) + 1, self.n)
        if i1 <= i0 or j1 <= j0:
            return None
        return (slice(j0, j1), slice(i0, i1))

    def grids(self, win):
        ys, xs = win
        return self.c[ys][:, None], self.c[xs][None, :]

    def paint(self, win, d, value):
        """Blend ``value`` in where the signed distance ``d`` (mm) < 0, a linear ramp of EDGE voxels."""
        m = np.clip(0.5 - d / (EDGE * self.vox), 0.0, 1.0).astype(np.float32)
        sub = self.v[win]
        sub += m * (np.float32(value) - sub)

    def ellipsoid_d(self, c, r, win=None):
        """(window, signed distance) of an axis-aligned ellipsoid at this slice, or (None, None)."""
        cx, cy, cz = c
        ax, ay, az = r
        dz = abs(self.z - cz) - 1.5 * self.vox
        if dz >= az:
            return None, None
        s = math.sqrt(max(0.0, 1.0 - (max(dz, 0.0) / az) ** 2))
        m = 2.0 * self.vox
        win = self.window(cx - ax * s - m, cx + ax * s + m, cy - ay * s - m, cy + ay * s + m)
        if win is None:
            return None, None
        y, x = self.grids(win)
        u, w, t = (x - cx) / ax, (y - cy) / ay, (self.z - cz) / az
        q = np.sqrt(u * u + w * w + t * t)
        g = np.sqrt((u / ax) ** 2 + (w / ay) ** 2 + (t / az) ** 2) / np.maximum(q, 1e-6)
        return win, (q - 1.0) / np.maximum(g, 1e-6)

    def ellipsoid(self, c, r, value):
        win, d = self.ellipsoid_d(c, r)
        if win is not None:
            self.paint(win, d, value)

    def tubes(self, packed, value):
        """Segments (p0, p1, radius) as capsules, each in its own small window."""
        p0, p1, rad = packed
        if rad.size == 0:
            return
        z = self.z
        m = rad + 1.5 * self.vox
        zlo = np.minimum(p0[:, 2], p1[:, 2]) - m
        zhi = np.maximum(p0[:, 2], p1[:, 2]) + m
        for k in np.flatnonzero((zlo <= z) & (zhi >= z)):
            a, b, r = p0[k], p1[k], float(rad[k])
            dvec = b - a
            dz = dvec[2]
            mk = r + 1.5 * self.vox
            if abs(dz) > 1e-9:                     # the part of the segment within z +- r
                ta, tb = sorted(((z - mk - a[2]) / dz, (z + mk - a[2]) / dz))
                ta, tb = max(ta, 0.0), min(tb, 1.0)
            else:
                ta, tb = 0.0, 1.0
            if tb < ta:
                continue
            qa, qb = a + ta * dvec, a + tb * dvec
            win = self.window(min(qa[0], qb[0]) - mk, max(qa[0], qb[0]) + mk,
                              min(qa[1], qb[1]) - mk, max(qa[1], qb[1]) + mk)
            if win is None:
                continue
            y, x = self.grids(win)
            px, py, pz = x - a[0], y - a[1], z - a[2]
            ll = float(dvec @ dvec)
            t = np.clip((px * dvec[0] + py * dvec[1] + pz * dvec[2]) / max(ll, 1e-12), 0.0, 1.0)
            dx, dy, dzz = px - t * dvec[0], py - t * dvec[1], pz - t * dvec[2]
            self.paint(win, np.sqrt(dx * dx + dy * dy + dzz * dzz) - r, value)


# --------------------------------------------------------------------------------------------
# one slice
# --------------------------------------------------------------------------------------------
def _slice(k: int, n: int, coords: np.ndarray, vox: float, scene: _Scene, seed: int) -> np.ndarray:
    z = float(coords[k])
    rng = np.random.default_rng((seed, n, k))
    v = np.full((n, n), AIR, np.float32)
    sl = _Slice(v, z, coords, vox)

    # body: nested layers of the elliptic cylinder (skin, fat, muscle, interior)
    a, b, cy = body_shape(z)
    win = sl.window(-a - 3 * vox, a + 3 * vox, cy - b - 3 * vox, cy + b + 3 * vox)
    y, x = sl.grids(win)
    u, w = x / a, (y - cy) / b
    q = np.sqrt(u * u + w * w)
    g = np.sqrt((u / a) ** 2 + (w / b) ** 2) / np.maximum(q, 1e-6)
    d = ((q - 1.0) / np.maximum(g, 1e-6)).astype(np.float32)     # mm to the skin surface
    # fat thickness: 8 mm in front, 14 mm at the flanks and the back
    ang = np.arctan2(w, u)
    fat_t = (8.0 + 6.0 * (1.0 - np.abs(np.sin(ang))) + 6.0 * np.clip(np.sin(ang), 0, 1)).astype(np.float32)
    sl.paint(win, d, SKIN)
    sl.paint(win, d + SKIN_T, FAT)
    sl.paint(win, d + SKIN_T + fat_t, MUSCLE)
    sl.paint(win, d + SKIN_T + fat_t + MUSCLE_T, SOFT)
    # paraspinal muscles
    for sx in (-30.0, 30.0):
        sl.ellipsoid((sx, 80.0 + cy, z), (25.0, 20.0, 1e6), MUSCLE)

    for c, r, val in ELLIPSOIDS_BEFORE_LUNGS:
        sl.ellipsoid(c, r, val)
    # lungs, with texture
    for c, r in LUNGS:
        lw, ld = sl.ellipsoid_d(c, r)
        if lw is not None:
            sl.paint(lw, ld, LUNG)
            inside = ld < -vox
            sub = v[lw]
            sub += np.where(inside, rng.standard_normal(sub.shape, dtype=np.float32) * 25.0, 0.0).astype(np.float32)
    sl.tubes(scene.vessels, LUNG_VESSEL)
    sl.tubes(scene.airways_wall, SKIN)
    sl.tubes(scene.airways_lumen, AIR)
    # heart and great vessels
    sl.ellipsoid(*HEART, MYOCARDIUM)
    for c, r in CHAMBERS:
        sl.ellipsoid(c, r, CONTRAST)
    sl.tubes(scene.contrast, CONTRAST)
    sl.tubes(scene.ivc, IVC)
    # abdominal organs
    for c, r, val in ORGANS:
        sl.ellipsoid(c, r, val)
    gc_, gr, gz = STOMACH_GAS
    gw, gd = sl.ellipsoid_d(gc_, gr)
    if gw is not None:
        sl.paint(gw, np.maximum(gd, (gc_[2] + gz) - z), AIR)

    _spine(sl, z, cy, rng)
    _ribs_and_sternum(sl, z, d, win, a, b, cy)

    v += rng.standard_normal(v.shape, dtype=np.float32) * np.float32(NOISE_SD)
    np.rint(v, out=v)
    np.clip(v, -1024, 3071, out=v)
    return v.astype(np.int16)


def _spine(sl: _Slice, z: float, cy: float, rng) -> None:
    if z > 175.0:
        return
    yb = SPINE_Y + cy * 0.5
    phase = (z + 1000.0) % VERT_PERIOD          # 0..DISC_T: disc, else vertebra
    in_disc = phase < DISC_T
    dz_vert = max(DISC_T - phase, phase - VERT_PERIOD) if not in_disc else min(phase, DISC_T - phase)
    # dz_vert: for a vertebra, negative inside (distance to its end plates); for a disc, the
    # distance to the nearest end plate (positive)
    m = 2 * sl.vox
    win = sl.window(-SPINE_R - m, SPINE_R + m, yb - SPINE_R - m, yb + SPINE_R + m)
    y, x = sl.grids(win)
    r2 = np.sqrt(x * x + (y - yb) ** 2) - SPINE_R
    if in_disc:
        sl.paint(win, np.maximum(r2, -dz_vert), DISC)
        return
    dv = np.maximum(r2, dz_vert)
    sl.paint(win, dv, CORTICAL_VERT)
    sl.paint(win, dv + 1.5, TRABECULAR)
    sub = sl.v[win]
    sub += np.where(dv < -2.0, rng.standard_normal(sub.shape, dtype=np.float32) * 60.0, 0.0).astype(np.float32)
    # neural arch around the canal, processes
    yc = yb + 33.0
    win = sl.window(-17 - m, 17 + m, yc - 17 - m, yc + 17 + m)
    y, x = sl.grids(win)
    rr = np.sqrt(x * x + (y - yc) ** 2)
    sl.paint(win, np.maximum(np.maximum(rr - 16.0, 10.0 - rr), dz_vert), ARCH)
    sl.paint(win, rr - 10.0, CANAL)
    if z < 140.0:
        for cxy, rxy in (((0.0, yc + 24.0), (5.0, 12.0)), ((-26.0, yc - 6.0), (13.0, 5.0)),
                         ((26.0, yc - 6.0), (13.0, 5.0))):
            w2, d2 = sl.ellipsoid_d((cxy[0], cxy[1], z), (rxy[0], rxy[1], 1e6))
            if w2 is not None:
                sl.paint(w2, np.maximum(d2, dz_vert), PROCESS)


RIB_Z0 = [150.0 - 24.0 * k for k in range(12)]
RIB_DROP, RIB_HALF_DEPTH, RIB_HALF_HEIGHT, RIB_U_END, CART_U_END = 40.0, 4.0, 6.0, 2.55, 2.95


def _ribs_and_sternum(sl: _Slice, z: float, d, win, a, b, cy) -> None:
    """Ribs and sternum in the body wall, using the body's distance map ``d`` (mm below the skin)."""
    if z > RIB_Z0[0] + RIB_HALF_HEIGHT + 4 or z < RIB_Z0[-1] - RIB_DROP - RIB_HALF_HEIGHT - 4:
        return
    band = np.abs(d - RIB_DEPTH) < RIB_HALF_DEPTH + 2 * sl.vox
    jj, ii = np.nonzero(band)
    if jj.size == 0:
        return
    ys, xs = win
    yy = sl.c[ys][jj]
    xx = sl.c[xs][ii]
    dd = d[jj, ii]
    # angle from the posterior midline (0) to the anterior midline (pi), per side
    uu = np.arctan2(np.abs(xx) / a, (yy - cy) / b).astype(np.float32)
    val = sl.v[ys, xs][jj, ii]
    vox = sl.vox
    for z0 in RIB_Z0:
        zc = z0 - RIB_DROP * (1.0 - np.cos(uu)) / 2.0
        near = np.abs(z - zc) < RIB_HALF_HEIGHT + 2 * vox
        if not near.any():
            continue
        rr = np.sqrt(((dd - RIB_DEPTH) / RIB_HALF_DEPTH) ** 2 + ((z - zc) / RIB_HALF_HEIGHT) ** 2)
        dist = (rr - 1.0) * RIB_HALF_DEPTH                          # mm, approximately
        bone = near & (uu > 0.15) & (uu < RIB_U_END)
        cart = near & (uu >= RIB_U_END) & (uu < CART_U_END) & (z0 < 140)
        for sel, outer, inner in ((bone, CORTICAL_RIB, TRABECULAR), (cart, CARTILAGE, CARTILAGE)):
            if not sel.any():
                continue
            m = np.clip(0.5 - dist[sel] / (EDGE * vox), 0, 1)
            val[sel] += m * (outer - val[sel])
            m2 = np.clip(0.5 - (dist[sel] + 1.2) / (EDGE * vox), 0, 1)
            val[sel] += m2 * (inner - val[sel])
    # sternum: anterior midline plate, z 20..140
    if 20.0 < z < 140.0:
        sel = (np.abs(xx) < 16.0) & (yy < cy) & (np.abs(dd - RIB_DEPTH) < 5.0 + vox)
        if sel.any():
            dist = np.maximum(np.abs(xx[sel]) - 15.0, np.abs(dd[sel] - RIB_DEPTH) - 5.0)
            m = np.clip(0.5 - dist / (EDGE * vox), 0, 1)
            val[sel] += m * (CORTICAL_STERNUM - val[sel])
            m2 = np.clip(0.5 - (dist + 1.5) / (EDGE * vox), 0, 1)
            val[sel] += m2 * (TRABECULAR - val[sel])
    sub = sl.v[ys, xs]
    sub[jj, ii] = val


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------
def phantom_ct(n: int = 512, *, fov_mm: float = FOV_MM, seed: int = 0, workers: int | None = None,
               out: np.ndarray | None = None, progress=None) -> np.ndarray:
    """The phantom as an int16 array [z, y, x] of n^3 voxels (HU); see the module docstring.

    ``out``: an (n, n, n) int16 array or memmap to fill (else one is allocated). ``workers``:
    threads (default: the usable cores, at most 8); the result does not depend on it.
    ``progress``: called with the number of slices done, now and then.
    """
    n = int(n)
    if n < 8:
        raise ValueError("n must be >= 8")
    vox = fov_mm / n
    coords = ((np.arange(n, dtype=np.float64) - (n - 1) / 2.0) * vox).astype(np.float32)
    scene = _Scene(seed)
    if out is None:
        out = np.empty((n, n, n), np.int16)
    elif out.shape != (n, n, n) or out.dtype != np.int16:
        raise ValueError("out must be an (n, n, n) int16 array")
    if workers is None:
        try:
            workers = len(os.sched_getaffinity(0))
        except AttributeError:
            workers = os.cpu_count() or 1
        workers = max(1, min(workers, 8))

    def work(k):
        out[k] = _slice(k, n, coords, vox, scene, seed)
        return k

    if workers == 1:
        for k in range(n):
            work(k)
            if progress and k % 32 == 31:
                progress(k + 1)
    else:
        with ThreadPoolExecutor(workers) as ex:
            for i, _ in enumerate(ex.map(work, range(n))):
                if progress and i % 32 == 31:
                    progress(i + 1)
    return out


def phantom_affine(n: int, fov_mm: float = FOV_MM) -> np.ndarray:
    """Voxel index -> LPS mm, the phantom's centre at the origin."""
    s = fov_mm / n
    a = np.diag([s, s, s, 1.0])
    a[:3, 3] = -(n - 1) / 2.0 * s
    return a


def phantom_volume(n: int = 512, *, fov_mm: float = FOV_MM, seed: int = 0, workers: int | None = None):
    """The phantom as a :class:`mrviewer.volume.Volume` (CT, HU, isotropic fov_mm / n spacing)."""
    from mrviewer.volume import Volume
    vox = phantom_ct(n, fov_mm=fov_mm, seed=seed, workers=workers)
    s = fov_mm / n
    return Volume(vox, (s, s, s), phantom_affine(n, fov_mm), "CT", "HU", f"phantom {n}^3 (benchmarks/phantom.py)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("n", type=int, nargs="?", default=256)
    ap.add_argument("-o", "--out", help="write a .npy (memory-mapped while generating)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=None)
    a = ap.parse_args(argv)
    t = time.perf_counter()
    if a.out:
        mm = np.lib.format.open_memmap(a.out, mode="w+", dtype=np.int16, shape=(a.n,) * 3)
        phantom_ct(a.n, seed=a.seed, workers=a.workers, out=mm)
        mm.flush()
        vox = mm
    else:
        vox = phantom_ct(a.n, seed=a.seed, workers=a.workers)
    dt = time.perf_counter() - t
    print(f"phantom {a.n}^3 ({vox.nbytes / 2**20:.0f} MiB) in {dt:.1f} s; range {vox.min()}..{vox.max()} HU"
          + (f"; wrote {a.out}" if a.out else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
