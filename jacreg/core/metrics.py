"""Similarity and deformation metrics reported in ``metrics.json``."""

from __future__ import annotations

import numpy as np


def ncc(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Normalised cross-correlation of two images (1 = identical up to gain and offset)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if mask is not None:
        a, b = a[mask], b[mask]
    a = a - a.mean()
    b = b - b.mean()
    denom = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / denom) if denom > 0 else 0.0


def mse(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean squared intensity difference on the [0, 1] scale."""
    diff = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    if mask is not None:
        diff = diff[mask]
    return float(np.mean(diff * diff))


def mutual_information(a: np.ndarray, b: np.ndarray, bins: int = 32) -> float:
    """Mutual information (nats) from a joint histogram of ``bins`` x ``bins`` on [0, 1].

    For ``a`` compared with itself this equals the entropy of ``a``'s histogram.
    """
    joint, _, _ = np.histogram2d(
        np.ravel(a), np.ravel(b), bins=bins, range=[[0.0, 1.0], [0.0, 1.0]]
    )
    p_ab = joint / joint.sum()
    p_a = p_ab.sum(axis=1, keepdims=True)
    p_b = p_ab.sum(axis=0, keepdims=True)
    nz = p_ab > 0
    return float((p_ab[nz] * np.log(p_ab[nz] / (p_a @ p_b)[nz])).sum())


def entropy(a: np.ndarray, bins: int = 32) -> float:
    """Shannon entropy (nats) of the image's histogram on [0, 1]."""
    hist, _ = np.histogram(np.ravel(a), bins=bins, range=(0.0, 1.0))
    p = hist[hist > 0] / hist.sum()
    return float(-(p * np.log(p)).sum())


def interior_mask(shape: tuple[int, int], border: float = 0.1) -> np.ndarray:
    """Bool mask excluding a ``border`` fraction of each side (at least one pixel)."""
    h, w = shape
    by, bx = max(1, int(round(border * h))), max(1, int(round(border * w)))
    mask = np.zeros(shape, dtype=bool)
    mask[by : h - by, bx : w - bx] = True
    return mask


def endpoint_error(field: np.ndarray, truth: np.ndarray, border: float = 0.1) -> float:
    """Mean end-point error (px) between two ``(H, W, 2)`` fields over the interior."""
    mask = interior_mask(field.shape[:2], border)
    err = np.linalg.norm(np.asarray(field, np.float64) - truth, axis=-1)
    return float(err[mask].mean())


def map_jacobian_min(field: np.ndarray) -> float:
    """Minimum Jacobian determinant of the map ``x -> x + field(x)`` (< 0 means folding)."""
    dux_dy, dux_dx = np.gradient(np.asarray(field[..., 0], np.float64))
    duy_dy, duy_dx = np.gradient(np.asarray(field[..., 1], np.float64))
    det = (1.0 + dux_dx) * (1.0 + duy_dy) - dux_dy * duy_dx
    return float(det.min())
