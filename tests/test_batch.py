"""Tests of ``jacreg batch``: frames as list/glob/stack, fixed and previous, resume, failures."""

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from jacreg.batch import compose, load_batch, run_batch
from jacreg.cli import main
from jacreg.config import resolve
from jacreg.run import run_experiment
from tests.conftest import FAST

#: FAST settings without pictures or page: the tests read numbers, not figures.
QUICK = {**FAST, "output": {"pictures": "none", "report": False}}


def blobs(dx: float, dy: float = 0.0, size: int = 32) -> np.ndarray:
    """Two smooth blobs shifted by (dx, dy) px, as 8-bit."""
    y, x = np.mgrid[0:size, 0:size].astype(float)
    image = (0.6 * np.exp(-((x - 13 - dx) ** 2 + (y - 14 - dy) ** 2) / 20.0)
             + 0.4 * np.exp(-((x - 19 - dx) ** 2 + (y - 19 - dy) ** 2) / 14.0))
    return np.rint(255 * image / image.max()).astype(np.uint8)


def write_frames(folder: Path, shifts) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for index, dx in enumerate(shifts):
        path = folder / f"f{index}.png"
        cv2.imwrite(str(path), blobs(dx))
        paths.append(path)
    return paths


def write_config(folder: Path, matching, **extra) -> Path:
    config = {"reference": "frames/f0.png", "matching": matching, **QUICK, **extra}
    path = folder / "batch.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False), encoding="utf-8")
    return path


def rows(folder: Path) -> list[dict]:
    with (folder / "summary.csv").open(newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def final_nodes(run_folder: Path) -> np.ndarray:
    with np.load(run_folder / "nodes.npz") as arrays:
        return arrays["final"]


@pytest.mark.slow
def test_parallel_batch_equals_single_runs(tmp_path):
    frames = write_frames(tmp_path / "frames", [0.0, 0.7, 1.4])
    config = write_config(tmp_path, ["frames/f0.png", "frames/f1.png", "frames/f2.png"])
    result = run_batch(config, tmp_path / "out", jobs=2, progress=False)
    assert result.failed == [] and len(result.ran) == 3
    for run_id, frame in zip(["000-f0", "001-f1", "002-f2"], frames, strict=True):
        # the same run by itself: the batch's config with this frame as matching
        raw = {**yaml.safe_load(config.read_text()), "matching": str(frame),
               "reference": str(frames[0])}
        folder, _ = run_experiment(resolve(raw), tmp_path / f"single-{frame.stem}",
                                   progress=False)
        np.testing.assert_array_equal(final_nodes(tmp_path / "out" / run_id),
                                      final_nodes(folder))
    summary = rows(tmp_path / "out")
    assert [r["run_id"] for r in summary] == ["000-f0", "001-f1", "002-f2"]
    assert all(r["status"] == "finished" and float(r["ncc_after"]) > 0.9 for r in summary)


def test_glob_resume_and_registered_stack(tmp_path):
    import tifffile

    write_frames(tmp_path / "frames", [0.0, 1.0, 2.0])
    config = write_config(tmp_path, "frames/*.png")
    out = tmp_path / "out"
    first = run_batch(config, out, jobs=1, progress=False)
    assert first.ran == ["000-f0", "001-f1", "002-f2"]
    stack = tifffile.imread(out / "registered.tif")
    assert stack.shape == (3, 32, 32) and stack.dtype == np.float32
    ok, pages = cv2.imreadmulti(str(out / "registered.tif"), flags=cv2.IMREAD_UNCHANGED)
    assert ok and len(pages) == 3
    np.testing.assert_array_equal(pages[2], stack[2])
    # registering moved frame 2 back toward frame 0: the error on the inner part shrinks
    reference = blobs(0.0).astype(np.float32)
    inner = np.s_[6:-6, 6:-6]
    before = np.abs(blobs(2.0).astype(np.float32) - reference)[inner].mean()
    after = np.abs(stack[2] - reference)[inner].mean()
    assert after < 0.5 * before
    modified = (out / "001-f1" / "metrics.json").stat().st_mtime_ns
    second = run_batch(config, out, jobs=1, progress=False)
    assert second.ran == [] and second.reused == first.ran
    assert (out / "001-f1" / "metrics.json").stat().st_mtime_ns == modified
    assert (out / "registered.tif").is_file()


def test_previous_chain_accumulates_translation(tmp_path):
    write_frames(tmp_path / "frames", [0.0, 1.0, 2.0])
    config = write_config(tmp_path, "frames/f*.png", batch={"reference": "previous"})
    out = tmp_path / "out"
    result = run_batch(config, out, jobs=1, progress=False)
    assert result.failed == []
    fields = np.load(out / "fields.npy")
    inner = np.s_[10:22, 10:22]  # where the blobs carry the signal
    mean_dx = fields[:, 10:22, 10:22, 0].mean(axis=(1, 2))
    # frame 2 was registered to frame 1 only: its composed field carries both 1 px steps
    # (measured 0, 0.995, 1.968 px)
    assert abs(mean_dx[0]) < 0.05
    assert abs(mean_dx[1] - 1.0) < 0.1
    assert abs(mean_dx[2] - 2.0) < 0.15
    own = np.load(out / "002-f2" / "nodes.npz")["field"][..., 0][inner].mean()
    assert abs(own - 1.0) < 0.15  # the pair itself is a 1 px step
    summary = rows(out)
    assert float(summary[2]["field_mean_x"]) > 1.2


def test_compose_adds_translations_and_samples_the_second_field():
    first = np.zeros((8, 8, 2), np.float32)
    first[..., 0] = 1.0
    second = np.zeros((8, 8, 2), np.float32)
    second[..., 1] = np.arange(8, dtype=np.float32)[None, :]  # dy grows with x
    total = compose(first, second)
    np.testing.assert_allclose(total[..., 0], 1.0)
    # second read at x + 1 (clamped at the border)
    np.testing.assert_allclose(total[3, :, 1], np.minimum(np.arange(8) + 1, 7))


def test_failing_frame_fails_alone(tmp_path):
    write_frames(tmp_path / "frames", [0.0, 1.0])
    cv2.imwrite(str(tmp_path / "frames" / "odd.png"), blobs(0.0, size=24))
    config = write_config(tmp_path, ["frames/f0.png", "frames/odd.png", "frames/f1.png"])
    out = tmp_path / "out"
    outcome = CliRunner().invoke(main, ["batch", str(config), "-o", str(out), "-j", "1", "-q"])
    assert outcome.exit_code == 1
    assert "1 of 3 images failed" in outcome.output
    summary = rows(out)
    assert [r["status"] for r in summary] == ["finished", "failed", "finished"]
    assert "24" in summary[1]["error"]
    assert (out / "errors" / "001-odd.txt").is_file()
    assert not (out / "001-odd").exists()
    stack = cv2.imreadmulti(str(out / "registered.tif"), flags=cv2.IMREAD_UNCHANGED)[1]
    assert len(stack) == 3 and np.isnan(stack[1]).all() and np.isfinite(stack[2]).all()


def test_multipage_tiff_is_read(tmp_path):
    import tifffile

    frames = np.stack([blobs(0.0), blobs(1.0)])
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "f0.png"), frames[0])
    tifffile.imwrite(tmp_path / "stack.tif", frames)
    config = write_config(tmp_path, "stack.tif")
    assert len(load_batch(config).frames) == 2
    out = tmp_path / "out"
    result = run_batch(config, out, jobs=1, progress=False)
    assert result.ran == ["000-stack-p0", "001-stack-p1"]
    np.testing.assert_array_equal(cv2.imread(str(out / "frames" / "0001.tif"),
                                             cv2.IMREAD_UNCHANGED), frames[1])
    assert tifffile.imread(out / "registered.tif").shape == (2, 32, 32)
    # the folder is the batch's own: a rerun with --force is allowed into it
    assert run_batch(config, out, jobs=1, progress=False, force=True).ran == result.ran


def test_bad_batch_section_and_foreign_folder_are_refused(tmp_path):
    write_frames(tmp_path / "frames", [0.0])
    config = write_config(tmp_path, "frames/*.png", batch={"reference": "next"})
    outcome = CliRunner().invoke(main, ["batch", str(config), "-o", str(tmp_path / "o")])
    assert outcome.exit_code == 2 and "batch" in outcome.output
    assert "Traceback" not in outcome.output
    config = write_config(tmp_path, "frames/nothing*.png")
    outcome = CliRunner().invoke(main, ["batch", str(config), "-o", str(tmp_path / "o")])
    assert outcome.exit_code == 2 and "no file matches" in outcome.output
    config = write_config(tmp_path, "frames/*.png")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    outcome = CliRunner().invoke(main, ["batch", str(config), "-o", str(foreign), "--force"])
    assert outcome.exit_code == 2 and (foreign / "notes.txt").read_text() == "mine"
    outcome = CliRunner().invoke(main, ["run", str(write_config(
        tmp_path, "frames/*.png", batch={"reference": "fixed"}))])
    assert outcome.exit_code == 2 and "jacreg batch" in outcome.output


def test_interrupt_keeps_finished_frames_and_writes_no_stack(tmp_path, monkeypatch):
    from jacreg.sweep import execution

    write_frames(tmp_path / "frames", [0.0, 1.0, 2.0])
    config = write_config(tmp_path, "frames/*.png")
    out = tmp_path / "out"
    real = execution.run_point
    calls = []

    def stop_at_the_second(config, folder):
        calls.append(folder)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(config, folder)

    monkeypatch.setattr(execution, "run_point", stop_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        run_batch(config, out, jobs=1, progress=False)
    assert [r["status"] for r in rows(out)] == ["finished", "pending", "pending"]
    assert not (out / "registered.tif").exists() and not (out / "001-f1").exists()
    monkeypatch.setattr(execution, "run_point", real)
    resumed = run_batch(config, out, jobs=1, progress=False)
    assert resumed.reused == ["000-f0"] and resumed.ran == ["001-f1", "002-f2"]


def test_validate_checks_every_frame(tmp_path):
    write_frames(tmp_path / "frames", [0.0, 1.0])
    config = write_config(tmp_path, ["frames/f0.png", "frames/f1.png"],
                          batch={"reference": "previous"})
    outcome = CliRunner().invoke(main, ["validate", str(config)])
    assert outcome.exit_code == 0, outcome.output
    assert "# batch: 2 frame(s), reference: previous, each valid" in outcome.output
    config = write_config(tmp_path, ["frames/f0.png", "frames/gone.png"], batch={})
    outcome = CliRunner().invoke(main, ["validate", str(config)])
    assert outcome.exit_code == 2 and "frame 001-gone" in outcome.output


def test_batch_errors_name_the_key(tmp_path):
    write_frames(tmp_path / "frames", [0.0])
    config = write_config(tmp_path, "frames/*.png", batch={"referense": "fixed"})
    outcome = CliRunner().invoke(main, ["batch", str(config), "-o", str(tmp_path / "o")])
    assert outcome.exit_code == 2
    assert "unknown config key 'batch.referense' (did you mean 'batch.reference'?)" \
        in outcome.output
    config = write_config(tmp_path, ["frames/f0.png"])
    outcome = CliRunner().invoke(main, ["run", str(config)])
    assert outcome.exit_code == 2 and "jacreg batch" in outcome.output
    config.write_text(yaml.safe_dump({"matching": "frames/*.png"}), encoding="utf-8")
    outcome = CliRunner().invoke(main, ["batch", str(config), "-o", str(tmp_path / "o")])
    assert outcome.exit_code == 2 and "'reference' is required" in outcome.output
    assert not (tmp_path / "o").exists()
