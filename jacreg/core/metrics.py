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
    joint = joint_histogram(a, b, bins)
    p_ab = joint / joint.sum()
    p_a = p_ab.sum(axis=1, keepdims=True)
    p_b = p_ab.sum(axis=0, keepdims=True)
    nz = p_ab > 0
    return float((p_ab[nz] * np.log(p_ab[nz] / (p_a @ p_b)[nz])).sum())


def joint_histogram(a: np.ndarray, b: np.ndarray, bins: int) -> np.ndarray:
    """``numpy.histogram2d(a, b, bins, range=[[0, 1], [0, 1]])``'s counts, by one bincount.

    ``histogram2d`` finds every value's bin by a binary search over the edges: at
    2048 px its calls were 1.1 of the 2.7 s that a run's two metric passes took.
    The bins here are numpy's own (:func:`unit_bins`), so the counts are the same.
    """
    if np.size(a) != np.size(b):
        raise ValueError(f"joint_histogram: {np.size(a)} values against {np.size(b)}")
    first, second = unit_bins(a, bins), unit_bins(b, bins)
    flat = first * bins
    flat += second
    # a pair with a value outside counts in one extra bin, dropped: no compress pass
    flat[(first < 0) | (second < 0)] = bins * bins
    counts = np.bincount(flat, minlength=bins * bins + 1)[:-1]
    return counts.reshape(bins, bins).astype(np.float64)


def unit_bins(values: np.ndarray, bins: int) -> np.ndarray:
    """The bin of each value among ``bins`` equal bins on [0, 1]; -1 outside or NaN.

    numpy's bins (``histogram2d``'s: ``edges[i] <= x < edges[i + 1]`` for the edges
    ``linspace(0, 1, bins + 1)``, 1 itself in the last bin). The floor of the scaled
    value is that bin except within rounding of an edge; only the values there are
    compared with the edges, so that the whole array takes a few passes.
    """
    values = np.ravel(np.asarray(values, dtype=np.float64))
    scaled = values * bins
    with np.errstate(invalid="ignore"):  # NaN: any index, replaced below
        index = scaled.astype(np.intp)
    np.minimum(index, bins - 1, out=index)
    offset = scaled - index
    near = np.flatnonzero((offset < EDGE_TOLERANCE) | (offset > 1.0 - EDGE_TOLERANCE))
    if near.size:
        edges = np.linspace(0.0, 1.0, bins + 1)
        kept, at = values[near], np.clip(index[near], 0, bins - 1)
        at -= kept < edges[at]
        at += (kept >= edges[np.minimum(at + 1, bins)]) & (at != bins - 1)
        index[near] = at
    index[~((values >= 0.0) & (values <= 1.0))] = -1  # False for NaN too
    return index


#: :func:`unit_bins` checks values this close (in bins) to an edge against the edge; the
#: scaled value's rounding error is some 1e-16 bins.
EDGE_TOLERANCE = 1e-9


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
    diff = np.asarray(field, np.float64) - truth
    err = np.hypot(diff[..., 0], diff[..., 1])  # linalg.norm over a last axis of 2 is slower
    return float(err[mask].mean())


def map_jacobian_min(field: np.ndarray) -> float:
    """Minimum Jacobian determinant of the map ``x -> x + field(x)`` (< 0 means folding)."""
    dux_dy, dux_dx = np.gradient(np.asarray(field[..., 0], np.float64))
    duy_dy, duy_dx = np.gradient(np.asarray(field[..., 1], np.float64))
    det = (1.0 + dux_dx) * (1.0 + duy_dy) - dux_dy * duy_dx
    return float(det.min())
