"""Start-up: ``import jacreg`` loads only what every registration needs (issue 13).

scipy (about 0.2 s of a 0.5 s import), numba (0.35 s), matplotlib, SimpleITK, tifffile
and dask are imported where they are used, so that ``import jacreg`` and the commands
that do not register stay quick.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from jacreg.core import masks, mesh, nullset

#: Top-level packages that ``import jacreg`` must leave unimported.
HEAVY = ("scipy", "numba", "llvmlite", "matplotlib", "SimpleITK", "tifffile", "dask")


def _imported_after(code: str, kernels: str | None) -> set[str]:
    """The top-level packages of ``HEAVY`` in ``sys.modules`` after ``code``, in a fresh process."""
    env = {k: v for k, v in os.environ.items() if k != "JACREG_KERNELS"}
    if kernels is not None:
        env["JACREG_KERNELS"] = kernels
    probe = (f"import sys; {code}; "
             f"print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}} & {set(HEAVY)!r})))")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          check=True, env=env)
    return set(done.stdout.split())


@pytest.mark.slow
@pytest.mark.parametrize("kernels", [None, "1"])
def test_import_jacreg_leaves_the_heavy_packages_unimported(kernels):
    # with the kernels on too: numba is imported by the first kernel call, not by the import
    code = "import jacreg, jacreg.core.kernels as k; k.available(1 << 20)"
    assert _imported_after(code, kernels) == set()


def test_fill_outside_fills_from_the_nearest_inside_pixel():
    image = np.arange(16.0).reshape(4, 4)
    inside = np.zeros((4, 4), dtype=bool)
    inside[1:3, 1:3] = True
    filled = masks.fill_outside(image, inside)
    np.testing.assert_array_equal(filled[1:3, 1:3], image[1:3, 1:3])
    assert filled[0, 0] == image[1, 1] and filled[3, 3] == image[2, 2]
    assert filled[0, 2] == image[1, 2] and filled[2, 3] == image[2, 2]


def _grids():
    """Class grids: random, mostly one class, and one class everywhere (a run without folds)."""
    rng = np.random.default_rng(3)
    yield rng.integers(-1, 2, size=(40, 33)).astype(np.int8)
    yield np.where(rng.random((17, 29)) < 0.9, 1, -1).astype(np.int8)
    for shape in [(1, 1), (1, 9), (9, 1), (6, 7)]:
        for value in (-1, 0, 1):
            yield np.full(shape, value, np.int8)


@pytest.mark.parametrize("classes", list(_grids()))
def test_label_regions_numbers_the_regions_as_scipy_does(classes):
    # OpenCV labels them now (no scipy import in a run): the same regions with the same ids
    from scipy import ndimage

    labels, count = nullset.label_regions(classes)
    expected, total = np.zeros(classes.shape, np.int32), 0
    for value in (-1, 0, 1):
        lab, n = ndimage.label(classes == value, structure=np.ones((3, 3), bool))
        expected[lab > 0] = lab[lab > 0] + total
        total += n
    np.testing.assert_array_equal(labels, expected)
    assert count == total == nullset.count_regions(classes)


@pytest.mark.slow  # a fresh process or a sweep: kept out of make test-fast
def test_a_registration_imports_no_scipy():
    # the fills of the rendering and of the masks, the regions of nodes.npz and the mask
    # outlines of the pictures use OpenCV: importing scipy.ndimage cost a run about 0.3 s
    code = ("import numpy as np, jacreg; y, x = np.mgrid[0:48, 0:48]; "
            "ref = np.exp(-((x - 23) ** 2 + (y - 24) ** 2) / 60.0); "
            "mat = np.exp(-((x - 25) ** 2 + (y - 23) ** 2) / 60.0); "
            "r = jacreg.register(ref, mat); assert not r.rendering.covered.all(); "
            "inside = (x - 24) ** 2 + (y - 24) ** 2 < 400; "
            "jacreg.register(ref, mat, reference_mask=inside, matching_mask=inside); "
            "from jacreg.report.images import outline_pixels; outline_pixels(inside, (48, 48)); "
            "from jacreg.core.nullset import label_regions; label_regions(r.cycle_classes[-1])")
    assert "scipy" not in _imported_after(code, None)


def test_render_fills_uncovered_pixels_from_the_nearest_covered_one():
    # a mesh shrunk towards its centre leaves the border uncovered: the field there is
    # the field of the nearest covered pixel (OpenCV's chamfer distance)
    positions = mesh.identity_positions((16, 16))
    centre = np.array([7.5, 7.5], dtype=positions.dtype)
    shrunk = (centre + (positions - centre) * 0.75).astype(positions.dtype)
    rendering = mesh.render(np.ones((16, 16), dtype=np.float32), shrunk)
    assert not rendering.covered.all() and rendering.covered.any()
    inner = rendering.field[rendering.covered]
    outer = rendering.field[~rendering.covered]
    assert np.isfinite(outer).all()
    # every uncovered value is one of the covered values (a copy, not an extrapolation)
    assert np.isin(outer[:, 0], inner[:, 0]).all() and np.isin(outer[:, 1], inner[:, 1]).all()


def test_fill_outside_needs_an_inside_pixel():
    with pytest.raises(ValueError, match="no inside pixel"):
        masks.fill_outside(np.zeros((3, 3)), np.zeros((3, 3), bool))


def test_outline_pixels_are_scipy_erosion_s_edge():
    # OpenCV's erosion with the 4-neighbour cross, beyond the image inside, as scipy's was
    from scipy import ndimage

    from jacreg.report.images import outline_pixels

    rng = np.random.default_rng(6)
    for inside in [rng.random((23, 31)) < 0.6, np.ones((5, 4), bool), np.eye(6, dtype=bool)]:
        expected = inside & ~ndimage.binary_erosion(inside, border_value=1)
        np.testing.assert_array_equal(outline_pixels(inside.astype(float), inside.shape),
                                      expected)


def test_fill_outside_takes_an_inside_pixel_within_the_chamfer_error_of_the_nearest():
    from scipy import ndimage

    rng = np.random.default_rng(5)
    known = rng.random((60, 50)) < 0.02
    rows, cols = np.mgrid[0:60, 0:50]
    values = np.stack([cols, rows], axis=-1).astype(np.float32)  # each pixel's own position
    filled = masks.fill_outside(values, known)
    np.testing.assert_array_equal(filled[known], values[known])
    assert known[filled[..., 1].astype(int), filled[..., 0].astype(int)].all()
    taken = np.hypot(filled[..., 0] - cols, filled[..., 1] - rows)
    exact = ndimage.distance_transform_edt(~known)
    assert np.all(taken <= exact * 1.04 + 1e-6)  # the 5x5 mask's error is under 4 %
    assert np.mean(taken <= exact + 1e-6) > 0.9  # mostly the very nearest one
