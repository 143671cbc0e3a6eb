"""Make the README's pictures: one pair registered with the defaults and with the thesis preset.

Run from the repository root: ``.venv/bin/python docs/make_figures.py``.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jacreg  # noqa: E402
from jacreg.io import read_image  # noqa: E402
from jacreg.report.mesh import draw_mesh, grid_lines_every  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PAIR = ROOT / "samples" / "64" / "phantom_rot10"


def main() -> None:
    reference = read_image(PAIR / "reference.png")
    matching = read_image(PAIR / "matching.png")
    truth = np.load(PAIR / "field.npy")
    runs = {
        "defaults": jacreg.register(reference, matching, ground_truth=truth),
        "preset: thesis": jacreg.register(reference, matching, {"preset": "thesis"},
                                          ground_truth=truth),
    }
    fig, axes = plt.subplots(2, 4, figsize=(13, 6.8))
    for row, (name, result) in zip(axes, runs.items(), strict=True):
        m = result.metrics
        panels = [
            ("reference", reference), ("matching", matching),
            (f"warped ({name})\nNCC {m['ncc_before']:.3f} -> {m['ncc_after']:.3f}", result.warped),
        ]
        for ax, (title, image) in zip(row[:3], panels, strict=True):
            ax.imshow(image, cmap="gray", vmin=0, vmax=1)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
        ax = row[3]
        ax.imshow(reference, cmap="gray", vmin=0, vmax=1)
        draw_mesh(ax, result.final, grid_lines_every(reference.shape, 32))
        ax.set_xlim(-0.5, reference.shape[1] - 0.5)
        ax.set_ylim(reference.shape[0] - 0.5, -0.5)
        ax.set_title(f"mesh ({name})\nEPE ratio {m['epe_ratio']:.2f}, "
                     f"folds {m['fold_fraction']:.1%}", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    out = ROOT / "docs" / "img" / "result-phantom-rot10.png"
    fig.savefig(out, dpi=90)
    print(f"wrote {out}")
    for name, result in runs.items():
        m = result.metrics
        print(f"{name}: EPE ratio {m['epe_ratio']:.3f}, NCC {m['ncc_after']:.3f}, "
              f"folds {m['fold_fraction']:.3f}, {m['wall_time_s']:.1f} s")


if __name__ == "__main__":
    main()
