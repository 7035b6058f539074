"""Image comparison metrics: PSNR and CIELUV colour difference (Delta E*uv).

Owns the image metrics the quality tests and benchmarks report; a leaf, no state.

Images are float RGB(A) in [0, 1], sRGB-encoded (what the ray caster writes to PNG). CIELUV
follows CIE 15 with the D65 white point; Delta E*uv is the Euclidean distance in L*u*v*
(about 1 is a just-noticeable difference, 6 a clearly visible one).
"""
from __future__ import annotations

import numpy as np

_SRGB_TO_XYZ = np.array([[0.4124564, 0.3575761, 0.1804375],
                         [0.2126729, 0.7151522, 0.0721750],
                         [0.0193339, 0.1191920, 0.9503041]])
_WHITE = _SRGB_TO_XYZ.sum(axis=1)  # D65 (Y = 1)


def psnr(a: np.ndarray, b: np.ndarray, peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB over the RGB channels (inf when equal)."""
    mse = float(np.mean((np.asarray(a, np.float64)[..., :3] - np.asarray(b, np.float64)[..., :3]) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(peak ** 2 / mse)


def srgb_to_luv(rgb: np.ndarray) -> np.ndarray:
    """sRGB in [0, 1] -> CIE L*u*v* (D65)."""
    c = np.clip(np.asarray(rgb, np.float64)[..., :3], 0.0, 1.0)
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = lin @ _SRGB_TO_XYZ.T
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    yr = y / _WHITE[1]
    L = np.where(yr > (6 / 29) ** 3, 116 * np.cbrt(yr) - 16, (29 / 3) ** 3 * yr)
    d = x + 15 * y + 3 * z
    dn = _WHITE[0] + 15 * _WHITE[1] + 3 * _WHITE[2]
    with np.errstate(invalid="ignore", divide="ignore"):
        up = np.where(d > 0, 4 * x / d, 0.0)
        vp = np.where(d > 0, 9 * y / d, 0.0)
    un, vn = 4 * _WHITE[0] / dn, 9 * _WHITE[1] / dn
    return np.stack([L, 13 * L * (up - un), 13 * L * (vp - vn)], axis=-1)


def delta_e_luv(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-pixel CIELUV colour difference Delta E*uv."""
    return np.linalg.norm(srgb_to_luv(a) - srgb_to_luv(b), axis=-1)


def compare(test: np.ndarray, ref: np.ndarray) -> dict:
    """PSNR (dB), mean Delta E*uv, share of pixels with Delta E > 6, max abs difference."""
    de = delta_e_luv(test, ref)
    return {"psnr": psnr(test, ref), "mean_de": float(de.mean()), "share_de_gt6": float(np.mean(de > 6)),
            "max_abs": float(np.abs(np.asarray(test)[..., :3] - np.asarray(ref)[..., :3]).max())}
