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


def test_fill_outside_imports_scipy_on_use_and_fills_from_the_nearest_inside_pixel():
    image = np.arange(16.0).reshape(4, 4)
    inside = np.zeros((4, 4), dtype=bool)
    inside[1:3, 1:3] = True
    filled = masks.fill_outside(image, inside)
    np.testing.assert_array_equal(filled[1:3, 1:3], image[1:3, 1:3])
    assert filled[0, 0] == image[1, 1] and filled[3, 3] == image[2, 2]
    assert filled[0, 2] == image[1, 2] and filled[2, 3] == image[2, 2]


def test_label_regions_imports_scipy_on_use_and_counts_as_opencv():
    rng = np.random.default_rng(3)
    classes = rng.integers(-1, 2, size=(12, 12)).astype(np.int8)
    labels, count = nullset.label_regions(classes)
    assert count == nullset.count_regions(classes)
    assert labels.min() == 1 and labels.max() == count


def test_render_fills_uncovered_pixels_from_the_nearest_covered_one():
    # a mesh shrunk towards its centre leaves the border uncovered: the field there is
    # the field of the nearest covered pixel (scipy's exact EDT, imported on use)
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
