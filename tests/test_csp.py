"""The continuous scatterplot, its critical curves and the csp.png picture (jacreg.csp)."""

from __future__ import annotations

import numpy as np
import pytest

from jacreg.core.mesh import mesh_triangles
from jacreg.io import read_image
from jacreg.report.csp import (
    TRIANGLE_AREA,
    continuous_scatterplot,
    critical_curves,
    data_extent,
    plot_csp,
    vertex_determinant,
)

from .conftest import SAMPLES


def _sample(pair: str = "phantom_rot05", size: int = 32):
    folder = SAMPLES / str(size) / pair
    return read_image(folder / "reference.png"), read_image(folder / "matching.png")


def _naive_csp(reference, matching, bins):
    """Triangle by triangle, every bin centre tested: the reference for the vectorised splat."""
    r0, r1, m0, m1 = data_extent(reference, matching)
    u = (reference.ravel() - r0) * bins / (r1 - r0)
    v = (matching.ravel() - m0) * bins / (m1 - m0)
    cu, cv = np.meshgrid(np.arange(bins) + 0.5, np.arange(bins) + 0.5)
    density = np.zeros((bins, bins))
    for tri in mesh_triangles(reference.shape):
        (ua, ub, uc), (va, vb, vc) = u[tri], v[tri]
        twice = (ub - ua) * (vc - va) - (uc - ua) * (vb - va)
        inside = np.zeros_like(density, dtype=bool)
        if abs(twice) >= 2.0:
            l1 = ((cu - ua) * (vc - va) - (uc - ua) * (cv - va)) / twice
            l2 = ((ub - ua) * (cv - va) - (cu - ua) * (vb - va)) / twice
            inside = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        if inside.any():
            density[inside] += TRIANGLE_AREA / (abs(twice) / 2)
        else:
            col = min(int((ua + ub + uc) / 3), bins - 1)
            row = min(int((va + vb + vc) / 3), bins - 1)
            density[row, col] += TRIANGLE_AREA
    return density


def test_mass_is_the_spatial_area():
    reference, matching = _sample()
    density, extent = continuous_scatterplot(reference, matching)
    triangles = 2 * (reference.shape[0] - 1) * (reference.shape[1] - 1)
    assert density.shape == (256, 256)
    assert extent == data_extent(reference, matching)
    assert density.min() >= 0
    assert density.sum() == pytest.approx(triangles * TRIANGLE_AREA, rel=5e-3)


def test_mass_of_a_folding_map():
    # noise folds the map everywhere: data-domain triangles overlap and many are slivers
    rng = np.random.default_rng(3)
    reference, matching = rng.uniform(size=(2, 24, 24))
    density, _ = continuous_scatterplot(reference, matching, bins=64)
    assert density.sum() == pytest.approx(23 * 23, rel=2e-2)


def test_vectorised_splat_matches_the_naive_loop():
    rng = np.random.default_rng(5)
    reference, matching = rng.uniform(size=(2, 7, 6))
    reference[2:4, 1:3] = 0.5  # a flat patch: degenerate triangles
    fast, _ = continuous_scatterplot(reference, matching, bins=40)
    np.testing.assert_allclose(fast, _naive_csp(reference, matching, 40), rtol=1e-12, atol=1e-12)


def test_linear_ramps_give_a_uniform_density_and_no_curves():
    h, w = 24, 32
    y, x = np.mgrid[0:h, 0:w].astype(float)
    reference, matching = x / w, y / h
    density, extent = continuous_scatterplot(reference, matching, bins=128)
    assert extent == pytest.approx((0.0, (w - 1) / w, 0.0, (h - 1) / h))
    covered = density[density > 0]
    # the bijective map covers the whole window once, without seams on shared edges
    assert covered.size == 128 * 128
    assert covered.std() / covered.mean() < 1e-9
    assert density.sum() == pytest.approx((h - 1) * (w - 1), rel=1e-9)
    curves = critical_curves(reference, matching)
    assert curves.spatial.shape == (0, 2, 2) and curves.data.shape == (0, 2, 2)


@pytest.mark.parametrize(("c", "k"), [(13.3, 0.25), (13.0, 0.0), (12.7, -0.4)])
def test_feature_lines_lie_on_the_analytic_nullset(c, k):
    # M = y/H, R = ((x - c)^2 + k x y) / W^2: central differences give exactly
    # d = (2 (x - c) + k y) / (W^2 H) away from the border columns, so d vanishes
    # on the line 2 x + k y = 2 c and is linear along every mesh edge near it
    h, w = 20, 24
    y, x = np.mgrid[0:h, 0:w].astype(float)
    reference = ((x - c) ** 2 + k * x * y) / w**2
    matching = y / h
    det = vertex_determinant(reference, matching)
    np.testing.assert_allclose(det[:, 2:-2], ((2 * (x - c) + k * y) / (w * w * h))[:, 2:-2],
                               atol=1e-15)
    curves = critical_curves(reference, matching)
    ends = curves.spatial.reshape(-1, 2)
    assert len(curves.spatial) >= h - 1  # one or more segments per row of cells
    distance = np.abs(2 * ends[:, 0] + k * ends[:, 1] - 2 * c) / np.hypot(2, k)
    assert distance.max() < 1e-6
    # the curve spans the image from top to bottom without gaps: consecutive rows meet
    assert ends[:, 1].min() == 0 and ends[:, 1].max() == h - 1
    # the data-domain end points are (R, M) at the same points (M is linear: exact)
    np.testing.assert_allclose(curves.data[..., 1], curves.spatial[..., 1] / h, atol=1e-12)
    low = np.minimum(reference.min(), 0)
    assert np.all((curves.data[..., 0] >= low) & (curves.data[..., 0] <= reference.max()))


def test_a_zero_plateau_is_outlined_once():
    # d = R_x M_y > 0 on a square, exactly 0 on the flat frame around it
    h = w = 12
    y, x = np.mgrid[0:h, 0:w].astype(float)
    reference, matching = np.clip(x, 3, 8) / w, np.clip(y, 3, 8) / h
    det = vertex_determinant(reference, matching)
    assert (det >= 0).all() and (det[3:9, 3:9] > 0).all() and (det == 0).sum() == h * w - 36
    curves = critical_curves(reference, matching)
    assert len(curves.spatial) > 0
    undirected = np.sort(curves.spatial.round(9), axis=1).reshape(-1, 4)
    assert len(np.unique(undirected, axis=0)) == len(curves.spatial)  # no duplicates
    # the outline of {d > 0} runs through the zero nodes next to the square ...
    ends = curves.spatial.reshape(-1, 2)
    np.testing.assert_array_equal(ends, ends.round())
    cols, rows = ends[:, 0].astype(int), ends[:, 1].astype(int)
    assert (det[rows, cols] == 0).all()
    assert ((rows >= 2) & (rows <= 9) & (cols >= 2) & (cols <= 9)).all()
    # ... and is closed: every end point is shared by exactly two segments
    _, counts = np.unique(ends, axis=0, return_counts=True)
    assert (counts == 2).all()


def test_plot_csp_writes_a_png(tmp_path):
    reference, matching = _sample()
    path = tmp_path / "csp.png"
    plot_csp(path, reference, matching)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
