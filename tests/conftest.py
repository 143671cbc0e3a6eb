"""Shared fixtures: paths of the bundled samples and small, fast configs."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

# the compiled kernels' threading layer as `jacreg run` chooses it (before numba loads)
os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"

#: Settings that keep a run on a 32x32 pair well under a second.
FAST = {
    "preprocess": {"blur": {"count": 4}},
    "multiscale": {"enabled": True, "step": 2},
    "stop": {"max_iterations": 60},
}


def sample_paths(pair: str, size: int = 32) -> dict[str, str]:
    """Absolute paths of one bundled pair."""
    folder = SAMPLES / str(size) / pair
    return {
        "reference": str(folder / "reference.png"),
        "matching": str(folder / "matching.png"),
        "ground_truth": str(folder / "field.npy"),
    }


@pytest.fixture
def write_config(tmp_path):
    """Write a YAML config into ``tmp_path`` and return its path."""

    def write(data: dict, name: str = "config.yaml") -> Path:
        path = tmp_path / name
        path.write_text(yaml.safe_dump(data), encoding="utf-8")
        return path

    return write


@pytest.fixture
def smooth_pair():
    """Two smooth 32x32 images (Gaussian blobs), the matching shifted by (1.0, 0.5) px."""
    y, x = np.mgrid[0:32, 0:32].astype(float)

    def blobs(dx: float, dy: float) -> np.ndarray:
        return (
            0.6 * np.exp(-((x - 12 - dx) ** 2 + (y - 14 - dy) ** 2) / 30.0)
            + 0.4 * np.exp(-((x - 20 - dx) ** 2 + (y - 19 - dy) ** 2) / 18.0)
        )

    return blobs(0.0, 0.0), blobs(1.0, 0.5)


@pytest.fixture(scope="session")
def make_samples():
    """The sample generator script (samples/make_samples.py), imported from its path."""
    spec = importlib.util.spec_from_file_location("make_samples", SAMPLES / "make_samples.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
