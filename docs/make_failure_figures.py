"""Pictures of docs/failure-modes.md: each failure mode of the thesis settings and its fix.

Run from the repository root: ``.venv/bin/python docs/make_failure_figures.py``.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jacreg  # noqa: E402
from jacreg.core.objectives import determinant_map
from jacreg.core.sampling import edge_normalize, image_gradient
from jacreg.io import read_image  # noqa: E402
from jacreg.report.mesh import draw_mesh, grid_lines_every  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
IMG = ROOT / "docs" / "img"


def sample_pair(name: str) -> tuple[Path, np.ndarray, np.ndarray]:
    """Folder, reference and matching of the bundled 64 px sample ``name``."""
    pair = ROOT / "samples" / "64" / name
    return pair, read_image(pair / "reference.png"), read_image(pair / "matching.png")


def save(fig, name: str, dpi: int = 90) -> None:
    fig.savefig(IMG / name, dpi=dpi)
    plt.close(fig)


def plateau_pair():
    """Reference: a vertical edge between two plateaus. Matching: a diagonal edge."""
    y, x = np.mgrid[0:32, 0:32].astype(float)
    reference = 0.2 + 0.6 / (1 + np.exp(-(x - 16) / 1.0))
    matching = 0.2 + 0.6 / (1 + np.exp(-((x - 16) + (y - 16)) / 1.4))
    return reference, matching


def plateau_figure() -> None:
    reference, matching = plateau_pair()
    mat_y, mat_x = np.gradient(matching)
    edge = np.hypot(mat_x, mat_y) > 0.05
    ref_y, ref_x = np.gradient(reference)
    plateau = np.hypot(ref_x, ref_y) < 1e-3
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.9))
    axes[0].imshow(matching, cmap="gray", vmin=0, vmax=1)
    axes[0].scatter(*np.nonzero(edge)[::-1], s=4, c="#ffcc00")
    axes[0].set_title("matching: its edge nodes (yellow)", fontsize=9)
    for ax, objective in zip(axes[1:], ("determinant", "ngf"), strict=True):
        result = jacreg.register(reference, matching, {
            "preset": "thesis", "optimize.objective": objective,
            "multiscale.enabled": False, "preprocess.blur.count": 0})
        end = result.final[edge]
        cells = np.clip(np.rint(end).astype(int), 0, 31)
        share = plateau[cells[:, 1], cells[:, 0]].mean()
        ax.imshow(reference, cmap="gray", vmin=0, vmax=1)
        ax.scatter(end[:, 0], end[:, 1], s=4, c="#ffcc00")
        ax.set_xlim(-0.5, 31.5)
        ax.set_ylim(31.5, -0.5)
        label = "thesis determinant" if objective == "determinant" else "NGF cost"
        ax.set_title(f"{label}: {share:.0%} of them end on a plateau", fontsize=9)
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    save(fig, "failure-plateau.png")


def bias_figure() -> None:
    _, reference, matching = sample_pair("phantom_rot10")
    raw = determinant_map(image_gradient(reference), image_gradient(matching))
    normed = determinant_map(edge_normalize(*image_gradient(reference), 0.1),
                             edge_normalize(*image_gradient(matching), 0.1))
    fig, axes = plt.subplots(1, 2, figsize=(8, 4))
    for ax, data, title in ((axes[0], raw, "raw determinant d"),
                            (axes[1], normed, "determinant of edge-normalised gradients")):
        limit = np.percentile(np.abs(data), 99)
        ax.imshow(data, cmap="RdBu", vmin=-limit, vmax=limit)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    save(fig, "failure-bias.png")


def coherence_figure() -> None:
    pair, reference, matching = sample_pair("elastic")
    truth = np.load(pair / "field.npy")
    settings = {
        "thesis (8-neighbour average)": {"preset": "thesis"},
        "thesis + elastic smoothing 2 px": {"preset": "thesis",
                                            "optimize.regularization.kind": "gaussian",
                                            "optimize.regularization.elastic_sigma": 2.0},
        "thesis, single scale": {"preset": "thesis", "multiscale.enabled": False},
        "defaults": {},
    }
    fig, axes = plt.subplots(1, len(settings), figsize=(4 * len(settings), 4.8))
    for ax, (name, overrides) in zip(axes, settings.items(), strict=True):
        result = jacreg.register(reference, matching, overrides, ground_truth=truth)
        m = result.metrics
        ax.imshow(reference, cmap="gray", vmin=0, vmax=1)
        draw_mesh(ax, result.final, grid_lines_every(reference.shape, 32))
        ax.set_xlim(-0.5, 63.5)
        ax.set_ylim(63.5, -0.5)
        ax.set_title(f"{name}\nEPE ratio {m['epe_ratio']:.2f}, folds {m['fold_fraction']:.0%}, "
                     f"moved {m['mean_displacement_px']:.1f} px", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.subplots_adjust(top=0.85)
    save(fig, "failure-coherence.png", dpi=80)


if __name__ == "__main__":
    plateau_figure()
    bias_figure()
    coherence_figure()
    print("wrote", ", ".join(sorted(p.name for p in IMG.glob("failure-*.png"))))
