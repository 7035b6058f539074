"""DICOM slice geometry (numpy): slices sorted along the slice normal, a misplaced end slice dropped,
the regular orthogonal grid, and the resampling of gantry tilt, missing slices and uneven gaps onto it.

Owns the series' geometry and its resampling; no state.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from .checks import check_dims


#: A gap along the slice normal this many times the typical gap is no run of missing slices:
#: the slice beyond it is misplaced (dropped, with a note, when it is a single end slice) or,
#: when that is ambiguous, the series is refused.
_OUTLIER_GAP = 10.0
#: Slice positions spread over more than this along the normal (mm) fit no patient.
_MAX_SPAN_MM = 3000.0


def series_axes(src: str, uid: str, recs: list[dict], notes: list[str]):
    """(row, column, normal) unit vectors and the (row, column) pixel spacing of a series."""
    first = recs[0]
    ps = first["ps"]
    if ps is None or len(ps) != 2 or not np.isfinite(ps).all() or min(ps) <= 0:
        ps = [1.0, 1.0]
        notes.append("no PixelSpacing in the headers: assumed 1 x 1 mm")
    elif any(r["ps"] is None or np.abs(np.subtract(r["ps"], ps)).max() > 1e-4 for r in recs):
        raise InputError(f"{src}: series {uid} mixes pixel spacings; cannot stack them into one volume")
    dr, dc = float(ps[0]), float(ps[1])  # PixelSpacing = (row spacing, column spacing)
    row = np.array(first["iop"][:3])
    col = np.array(first["iop"][3:])
    if min(np.linalg.norm(row), np.linalg.norm(col), np.linalg.norm(np.cross(row, col))) < 0.5:
        raise InputError(f"{src}: series {uid}: ImageOrientationPatient {first['iop']} is not two unit "
                         f"direction cosines; the headers are corrupt")
    row /= np.linalg.norm(row)
    col /= np.linalg.norm(col)
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    return row, col, normal, dr, dc


def sorted_slices(src: str, uid: str, recs: list[dict], normal, notes: list[str]):
    """Slices sorted along the normal, a single misplaced end slice dropped: (recs, ipp, t, median gap)."""
    ipp = np.array([r["ipp"] for r in recs])
    t = ipp @ normal
    order = np.argsort(t, kind="stable")
    recs, ipp, t = [recs[i] for i in order], ipp[order], t[order]
    keep = _misplaced_slice(src, uid, recs, t, notes)
    if keep is not None:
        recs, ipp, t = [recs[i] for i in keep], ipp[keep], t[keep]
    span = float(t[-1] - t[0])
    if span > _MAX_SPAN_MM:
        raise InputError(f"{src}: series {uid}: slice positions span {span / 1000:.2f} m along the slice normal "
                         f"(from {recs[0]['path'].name} to {recs[-1]['path'].name}), more than any patient: "
                         f"ImagePositionPatient is wrong in some slices")
    gaps = np.diff(t)
    pos_gaps = gaps[gaps > 1e-3]
    med = float(np.median(pos_gaps)) if pos_gaps.size else 0.0
    dup = gaps <= max(1e-3, 0.05 * med)
    if dup.any():
        i = int(np.argmax(dup))
        raise InputError(f"{src}: series {uid} has slices at the same position ({int(dup.sum())} duplicate(s), "
                         f"e.g. {recs[i]['path'].name} and {recs[i + 1]['path'].name} at {t[i]:.2f} mm along "
                         f"the normal): several echoes/phases/time points in one series are not supported")
    return recs, ipp, t, med


def _misplaced_slice(src: str, uid: str, recs: list[dict], t: np.ndarray, notes: list[str]):
    """Indices of the slices to keep when one end slice lies far beyond the others (with a note);
    None when all is well; refuses a jump that leaves more than one slice on each side."""
    gaps = np.diff(t)
    pos = np.sort(gaps[gaps > 1e-3])
    if len(t) < 3 or pos.size < 2:
        return None
    ref = float(np.median(pos[:-1]))  # the typical gap, the largest one left out
    big = np.nonzero(gaps > _OUTLIER_GAP * ref)[0]
    if big.size == 0:
        return None
    i = int(big[0])
    if big.size == 1 and i in (0, len(gaps) - 1):
        k = 0 if i == 0 else len(t) - 1
        notes.append(f"dropped slice {recs[k]['path'].name}: its ImagePositionPatient lies {gaps[i]:.1f} mm "
                     f"along the slice normal from the next slice, {gaps[i] / ref:.0f} times the typical gap "
                     f"of {ref:.3g} mm (a misplaced slice)")
        return np.delete(np.arange(len(t)), k)
    raise InputError(f"{src}: series {uid}: slice positions jump by {gaps[i]:.1f} mm between "
                     f"{recs[i]['path'].name} and {recs[i + 1]['path'].name} ({big.size} such jump(s), the "
                     f"typical gap is {ref:.3g} mm): ImagePositionPatient is wrong in some slices or the series "
                     f"holds separate stacks; give a folder with one contiguous stack")


def series_grid(src: str, uid: str, recs, ipp, t, med, axes, notes: list[str]):
    """(affine, resampling plan or None): a regular untilted series is used as it is; else the
    plan (nz, ny, nx, step, row offsets, column offsets) of a regular orthogonal grid."""
    row, col, normal, dr, dc = axes
    rows, cols = recs[0]["rows"], recs[0]["cols"]
    gaps = np.diff(t)
    inplane = (ipp - ipp[0]) - (t - t[0])[:, None] * normal
    u = inplane @ row  # in-plane drift along the row direction (mm)
    v = inplane @ col  # ... along the column direction (mm)
    drift = float(np.hypot(u, v).max())
    tilted = drift > 0.05 * min(dr, dc)
    tol = max(1e-3, 0.02 * med)
    regular = bool(np.abs(gaps - med).max() <= tol)
    affine = np.eye(4)
    affine[:3, 0] = row * dc
    affine[:3, 1] = col * dr
    affine[:3, 3] = ipp[0]
    if regular and not tilted:
        affine[:3, 2] = normal * float((t[-1] - t[0]) / (len(t) - 1))
        return affine, None
    step = _resampled_step(gaps, med, tol, regular, t, notes)
    if not tilted:
        u = np.zeros_like(u)
        v = np.zeros_like(v)
    _check_drift(src, uid, recs, t, u, v, cols * dc, rows * dr)
    umin, umax, vmin, vmax = float(u.min()), float(u.max()), float(v.min()), float(v.max())
    nx = cols + int(np.ceil((umax - umin) / dc - 0.01))
    ny = rows + int(np.ceil((vmax - vmin) / dr - 0.01))
    nz = int(np.floor((t[-1] - t[0]) / step + 1e-3)) + 1
    check_dims(src, (nx, ny, nz), "resampling would give")
    if tilted:
        stack_dir = ipp[-1] - ipp[0]
        cosang = abs(float(stack_dir @ normal)) / float(np.linalg.norm(stack_dir))
        angle = float(np.degrees(np.arccos(min(1.0, cosang))))
        tag = recs[0]["tilt"]
        tagtxt = f", GantryDetectorTilt {float(tag):g} deg" if tag not in (None, "") else ""
        notes.append(f"resampled gantry tilt {angle:.1f} deg{tagtxt} onto a regular grid: slices shifted "
                     f"in-plane by up to {drift:.1f} mm, grid widened to {nx} x {ny} to keep all data")
    affine[:3, 2] = normal * step
    affine[:3, 3] = ipp[0] + umin * row + vmin * col
    return affine, (nz, ny, nx, step, (vmin - v) / dr, (umin - u) / dc)


def _resampled_step(gaps, med, tol, regular, t, notes: list[str]) -> float:
    """Slice spacing of the regular grid (see the :mod:`mrviewer.reading` doc), with a note on why it is needed."""
    ratio = gaps / med
    whole = np.abs(ratio - np.round(ratio)) <= max(0.05, tol / med)
    if not regular and whole.all():
        where = np.nonzero(np.round(ratio) >= 2)[0]
        listed = ", ".join(f"{gaps[i]:.2f} mm between {t[i]:.2f} and {t[i + 1]:.2f}" for i in where[:5])
        more = f" and {where.size - 5} more" if where.size > 5 else ""
        notes.append(f"missing slice(s): {int(np.round(ratio[where]).sum() - where.size)} slice(s) absent, "
                     f"gap of {listed}{more} mm along the slice normal (spacing {med:.3g} mm); filled by "
                     f"linear interpolation")
        return med
    if not regular:
        step = float(gaps[gaps >= 0.5 * med].min())
        notes.append(f"uneven slice gaps ({gaps.min():.3g}-{gaps.max():.3g} mm); resampled onto a regular "
                     f"{step:.3g} mm grid by linear interpolation along the slice normal")
        return step
    return float((t[-1] - t[0]) / (len(t) - 1))


def _check_drift(src: str, uid: str, recs, t, u, v, width: float, height: float) -> None:
    """In-plane drift (gantry tilt) wider than the field of view: some slice's position is wrong."""
    if float(np.ptp(u)) <= width and float(np.ptp(v)) <= height:
        return
    fit = lambda a: np.polyval(np.polyfit(t - t[0], a, 1), t - t[0])  # noqa: E731 - a tilt drifts linearly
    k = int(np.argmax(np.hypot(u - fit(u), v - fit(v))))
    raise InputError(f"{src}: series {uid}: slice positions drift in-plane by {float(np.ptp(u)):.1f} x "
                     f"{float(np.ptp(v)):.1f} mm, more than the {width:.0f} x {height:.0f} mm field of view "
                     f"(e.g. {recs[k]['path'].name}): ImagePositionPatient is wrong in some slices")


def _interp_axis(a: np.ndarray, pos: np.ndarray, axis: int):
    """Linear interpolation of a (float32) along one axis at positions pos; plus a validity mask."""
    n = a.shape[axis]
    i0 = np.floor(pos + 1e-6).astype(np.intp)
    f = np.clip(pos - i0, 0.0, 1.0).astype(np.float32)
    valid = (pos >= -1e-6) & (pos <= n - 1 + 1e-6)
    v0 = np.take(a, np.clip(i0, 0, n - 1), axis=axis)
    if np.all(f < 1e-6):
        return v0, valid
    v1 = np.take(a, np.clip(i0 + 1, 0, n - 1), axis=axis)
    shape = [1] * a.ndim
    shape[axis] = -1
    f = f.reshape(shape)
    return v0 + (v1 - v0) * f, valid


def _shift_slice(img: np.ndarray, oy: float, ox: float, ny: int, nx: int):
    """out[y, x] = img[y + oy, x + ox] (bilinear); returns (out, valid rows, valid columns)."""
    a = img.astype(np.float32, copy=False)
    tmp, vy = _interp_axis(a, np.arange(ny) + oy, 0)
    out, vx = _interp_axis(tmp, np.arange(nx) + ox, 1)
    return out, vy, vx


def resample_slices(vox, t, oy, ox, step, nz, ny, nx, fill) -> np.ndarray:
    """Regular slices at t[0] + k*step: linear along the normal between neighbouring slices,
    each slice shifted in-plane by (oy, ox) pixels."""
    out = np.empty((nz, ny, nx), dtype=vox.dtype)
    is_int = vox.dtype.kind in "iu"
    cache: dict[int, np.ndarray] = {}

    def shifted(i):
        if i not in cache:
            if len(cache) > 2:
                cache.pop(min(cache))
            cache[i] = _shift_slice(vox[i], oy[i], ox[i], ny, nx)
        return cache[i]

    for k in range(nz):
        s = t[0] + k * step
        i = int(np.clip(np.searchsorted(t, s, side="right") - 1, 0, len(t) - 2))
        w = float(np.clip((s - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0))
        if w < 1e-6:
            res, vy, vx = shifted(i)
        elif w > 1 - 1e-6:
            res, vy, vx = shifted(i + 1)
        else:
            (a0, vy0, vx0), (a1, vy1, vx1) = shifted(i), shifted(i + 1)
            res = a0 * np.float32(1.0 - w) + a1 * np.float32(w)
            vy, vx = vy0 & vy1, vx0 & vx1  # inside both neighbouring slices, else fill
        out[k] = np.rint(res) if is_int else res
        out[k, ~vy, :] = fill
        out[k][:, ~vx] = fill
    return out
