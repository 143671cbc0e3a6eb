"""Tests of ``jacreg sweep``: the grid, the output folder, resuming, failures, parallel runs."""

import csv
import os
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from jacreg import sweep
from jacreg.cli import main
from jacreg.errors import ConfigError, MissingExtraError, OutputExistsError
from jacreg.report.montage import Axis, Cell, plot_montage
from jacreg.sweep import execution as _execution  # noqa: F401 - patched as sweep.execution

PAIR = Path(__file__).parents[1] / "samples" / "32" / "phantom_rot05"
#: Small settings so that one run on 32x32 takes a fraction of a second.
TINY = {
    "preprocess": {"blur": {"count": 4}},
    "multiscale": {"enabled": False},
    "stop": {"max_iterations": 20},
    # the basic pictures (grid.png among them) are all the sweep's montages read
    "output": {"pictures": "basic"},
}
GRID = {"mode": ["global", "local-rigid"], "optimize.step": [0.5, 0.25]}
IDS = ["mode-global_step-0.5", "mode-global_step-0.25",
       "mode-local-rigid_step-0.5", "mode-local-rigid_step-0.25"]


def write_config(folder: Path, grid: dict, **extra) -> Path:
    """A sweep config in ``folder`` with image paths relative to it."""
    folder.mkdir(parents=True, exist_ok=True)
    config = {
        "reference": os.path.relpath(PAIR / "reference.png", folder),
        "matching": os.path.relpath(PAIR / "matching.png", folder),
        "ground_truth": os.path.relpath(PAIR / "field.npy", folder),
        **TINY,
        "sweep": grid,
        **extra,
    }
    path = folder / "sweep.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False), encoding="utf-8")
    return path


def read_summary(folder: Path, drop=("wall_time_s",)) -> list[dict]:
    with (folder / "summary.csv").open(newline="", encoding="utf-8") as handle:
        return [{k: v for k, v in row.items() if k not in drop} for row in csv.DictReader(handle)]


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The 2x2 sweep run once in this process: ``(config path, output folder, result)``."""
    root = tmp_path_factory.mktemp("serial")
    config = write_config(root / "config", GRID)
    out = root / "out"
    result = sweep.run_sweep(config, out, jobs=1, progress=False)
    return config, out, result


def test_sweep_writes_runs_summary_and_montage(serial):
    _, out, result = serial
    assert result.ran == IDS and not result.failed and not result.reused
    for run_id in IDS:
        assert {"warped.png", "metrics.json", "config.yaml", "grid.png", "sad.csv"} <= {
            p.name for p in (out / run_id).iterdir()}
    rows = read_summary(out, drop=())
    assert [r["run_id"] for r in rows] == IDS
    assert {r["status"] for r in rows} == {"finished"}
    assert [(r["mode"], r["optimize.step"]) for r in rows] == [
        ("global", "0.5"), ("global", "0.25"), ("local-rigid", "0.5"), ("local-rigid", "0.25")]
    for column in ("sad_final", "ncc_before", "ncc_after", "mse_before", "mse_after",
                   "fold_fraction", "iterations", "wall_time_s", "epe_mean", "epe_ratio"):
        assert all(r[column] != "" for r in rows), column
    for name in ("montage.png", "montage_grid.png", "sweep.yaml"):
        assert (out / name).stat().st_size > 0
    stored = yaml.safe_load((out / IDS[1] / "config.yaml").read_text())
    assert stored["optimize"]["step"] == 0.25 and stored["mode"] == "global"
    assert Path(stored["reference"]).is_absolute()  # resolved against the config's folder


def test_rerun_skips_every_finished_run(serial):
    config, out, _ = serial
    before = {i: (out / i / "metrics.json").stat().st_mtime_ns for i in IDS}
    summary = read_summary(out, drop=())
    result = sweep.run_sweep(config, out, jobs=1, progress=False)
    assert result.reused == IDS and result.ran == []
    assert {i: (out / i / "metrics.json").stat().st_mtime_ns for i in IDS} == before
    assert read_summary(out, drop=()) == summary


def test_stale_run_is_rerun(serial, tmp_path, monkeypatch):
    config, out, _ = serial
    copy_out = tmp_path / "out"
    shutil.copytree(out, copy_out)
    stored = copy_out / IDS[0] / "config.yaml"
    data = yaml.safe_load(stored.read_text())
    data["stop"]["max_iterations"] = 7
    stored.write_text(yaml.safe_dump(data))
    calls = []

    def fake(config, folder):
        calls.append(Path(folder).name)
        return {"status": "failed", "error": "stub"}

    monkeypatch.setattr(sweep.execution, "run_point", fake)
    result = sweep.run_sweep(config, copy_out, jobs=1, progress=False)
    assert calls == [IDS[0]] and result.reused == IDS[1:]


@pytest.mark.slow
def test_parallel_matches_serial(serial, tmp_path):
    config, out, _ = serial
    result = sweep.run_sweep(config, tmp_path / "par", jobs=2, progress=False)
    assert sorted(result.ran) == sorted(IDS)
    assert read_summary(tmp_path / "par") == read_summary(out)


@pytest.mark.slow
def test_dask_cluster_matches_serial(serial, tmp_path):
    distributed = pytest.importorskip("distributed")
    config, out, _ = serial
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        result = sweep.run_sweep(config, tmp_path / "dask", scheduler=cluster.scheduler_address,
                                 progress=False)
    assert sorted(result.ran) == sorted(IDS)
    assert read_summary(tmp_path / "dask") == read_summary(out)


@pytest.mark.slow
def test_invalid_value_fails_alone(tmp_path):
    config = write_config(tmp_path / "config", {"optimize.step": [0.5, -1]})
    out = tmp_path / "out"
    result = sweep.run_sweep(config, out, jobs=2, progress=False)
    good, bad = "step-0.5", "step--1"
    assert result.ran == [good] and result.failed == [bad]
    rows = {r["run_id"]: r for r in read_summary(out)}
    assert rows[good]["status"] == "finished" and rows[good]["error"] == ""
    assert rows[bad]["status"] == "failed" and "optimize.step" in rows[bad]["error"]
    assert rows[bad]["sad_final"] == ""
    assert not (out / bad).exists()
    assert "optimize.step" in (out / "errors" / f"{bad}.txt").read_text()
    assert (out / "montage.png").is_file()
    again = sweep.run_sweep(config, out, jobs=1, progress=False)
    assert again.reused == [good] and again.failed == [bad]


@pytest.mark.slow
def test_interrupt_keeps_finished_runs(tmp_path, monkeypatch):
    config = write_config(tmp_path / "config", {"optimize.step": [0.5, 0.25, 0.125]})
    out = tmp_path / "out"
    real = sweep.run_point

    def interrupted(config, folder):
        if Path(folder).name != "step-0.5":
            raise KeyboardInterrupt
        return real(config, folder)

    monkeypatch.setattr(sweep.execution, "run_point", interrupted)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(config, out, jobs=1, progress=False)
    rows = read_summary(out)
    assert [r["status"] for r in rows] == ["finished", "pending", "pending"]
    assert sorted(p.name for p in out.iterdir() if p.name.startswith("step")) == ["step-0.5"]
    assert not list(out.glob(".*partial*"))
    calls = []
    monkeypatch.setattr(sweep.execution, "run_point", lambda c, f: calls.append(Path(f).name) or {
        "status": "failed", "error": "stub"})
    result = sweep.run_sweep(config, out, jobs=1, progress=False)
    assert result.reused == ["step-0.5"] and calls == ["step-0.25", "step-0.125"]


def test_cli_resumes_quietly(serial):
    config, out, _ = serial
    outcome = CliRunner().invoke(main, ["sweep", str(config), "-o", str(out), "-q"])
    assert outcome.exit_code == 0, outcome.output
    assert outcome.output == ""


def test_cli_reports_unknown_sweep_key(tmp_path):
    config = write_config(tmp_path, {"optimize.stpe": [0.5]})
    outcome = CliRunner().invoke(main, ["sweep", str(config), "-o", str(tmp_path / "out")])
    assert outcome.exit_code == 2
    assert "unknown sweep key 'sweep.optimize.stpe' (did you mean 'optimize.step'?)" in (
        outcome.output)
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------
# checks that need no run


def raw_sweep(grid, **extra):
    return {"reference": str(PAIR / "reference.png"), "matching": str(PAIR / "matching.png"),
            "sweep": grid, **extra}


@pytest.mark.parametrize(("raw", "message"), [
    (raw_sweep({"mode": "global"}), "'mode' must map to a non-empty list"),
    (raw_sweep({"mode": []}), "'mode' must map to a non-empty list"),
    (raw_sweep({"mode": ["global", "global"]}), "more than once"),
    (raw_sweep({"output.folder": ["a", "b"]}), "cannot be swept"),
    (raw_sweep({"preprocess.blur": [{"count": 1}], "preprocess.blur.count": [1]}), "overlap"),
    (raw_sweep(None), "needs a 'sweep:' section"),
    (raw_sweep({"mode": ["global"]}, table={"rows": ["mod"]}),
     "'mod' is not a swept key (did you mean 'mode'?)"),
    (raw_sweep({"mode": ["global"]}, table={"colums": ["mode"]}), "did you mean 'columns'?"),
    (raw_sweep({"mode": ["global"], "optimize.step": [1]}, table={"rows": ["mode"],
               "columns": []}), "'optimize.step' is in neither rows nor columns"),
    (raw_sweep({"mode": ["global"]}, optimise={"step": 1}), "unknown config key 'optimise'"),
    ({"sweep": {"mode": ["global"]}}, "'reference' is required"),
])
def test_bad_sweep_configs(raw, message, tmp_path):
    with pytest.raises(ConfigError, match=re.escape(message)):
        sweep.parse_sweep(raw, tmp_path / "s.yaml")


def test_table_defaults_and_grid_order(tmp_path):
    grid = {"mode": ["global", "local-rigid", "local-non-rigid"],
            "multiscale.enabled": [False, True],
            "preprocess.perona_malik.iterations": [0, 10, 100, 1000]}
    parsed = sweep.parse_sweep(raw_sweep(grid), tmp_path / "s.yaml")
    assert parsed.rows == ("mode",)
    assert parsed.columns == ("multiscale.enabled", "preprocess.perona_malik.iterations")
    points = sweep.grid_points(parsed)
    assert len(points) == 24 and len({p.run_id for p in points}) == 24
    assert points[1].run_id == "mode-global_enabled-false_iterations-10"
    assert points[-1].values == {"mode": "local-non-rigid", "multiscale.enabled": True,
                                 "preprocess.perona_malik.iterations": 1000}
    single = sweep.parse_sweep(raw_sweep({"mode": ["global"]}), tmp_path / "s.yaml")
    assert (single.rows, single.columns) == ((), ("mode",))


def test_run_ids_are_short_safe_and_unique():
    assert sweep.short_names(["preprocess.blur.apply_to", "preprocess.perona_malik.apply_to",
                              "mode"]) == ["blur.apply_to", "perona_malik.apply_to", "mode"]
    ids = sweep.run_ids(["mode"], [["a b"], ["a/b"], ["A"], ["a"], ["x" * 300], [[32, 0]]])
    assert len({i.casefold() for i in ids}) == len(ids)
    assert all(len(i) <= sweep.spec.MAX_ID + 10 and "/" not in i and " " not in i for i in ids)
    assert ids[-1] == "mode-32,0"
    assert ids[0].startswith("mode-a~b-h") and ids[2].startswith("mode-A-h")


def test_output_folder_rules(tmp_path):
    parsed = sweep.parse_sweep(raw_sweep({"mode": ["global"]}), tmp_path / "s.yaml")
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(OutputExistsError, match="holds no sweep"):
        sweep.prepare_folder(other, parsed, force=False)
    with pytest.raises(OutputExistsError, match="not written by jacreg"):
        sweep.prepare_folder(other, parsed, force=True)  # --force only into jacreg's own
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]
    mine = tmp_path / "mine"
    sweep.prepare_folder(mine, parsed, force=False)
    relabelled = sweep.parse_sweep(raw_sweep({"mode": ["global"]}, table={"columns": "mode"}),
                                   tmp_path / "s.yaml")
    sweep.prepare_folder(mine, relabelled, force=False)  # a new table: layout resumes
    changed = sweep.parse_sweep(raw_sweep({"mode": ["global", "local-rigid"]}),
                                tmp_path / "s.yaml")
    with pytest.raises(OutputExistsError, match="different sweep.*use --force"):
        sweep.prepare_folder(mine, changed, force=False)
    sweep.prepare_folder(mine, changed, force=True)
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputExistsError, match="not a folder"):
        sweep.prepare_folder(tmp_path / "file", parsed, force=True)


def test_missing_distributed_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'jacreg\[distributed\]'"):
        sweep.connect("tcp://127.0.0.1:1")


def test_montage_two_level_header(tmp_path):
    columns = Axis(("multi-scale", "iterations"),
                   tuple((a, b) for a in ("false", "true") for b in ("0", "10")))
    assert columns.spans(0) == [(0, 2, "false"), (2, 2, "true")]
    assert columns.spans(1) == [(0, 1, "0"), (1, 1, "10"), (2, 1, "0"), (3, 1, "10")]
    rows = Axis(("mode",), (("global",), ("local-rigid",)))
    image = np.linspace(0, 1, 64).reshape(8, 8)
    path = tmp_path / "m.png"
    plot_montage(path, rows, columns, {(0, 0): Cell("failed")},
                 side=[("reference", image, "caption")], title="t")
    assert path.stat().st_size > 0


def test_callback_counts_every_grid_point_and_the_failures(tmp_path, monkeypatch, capsys):
    config = write_config(tmp_path / "config", {"optimize.step": [0.5, 0.25, 0.125]})
    monkeypatch.setattr(sweep.execution, "run_point",
                        lambda config, folder: {"status": "failed", "error": "stub"})
    reports = []
    sweep.run_sweep(config, tmp_path / "out", jobs=1, progress=False, callback=reports.append)
    assert [(r.done, r.total, r.failed) for r in reports] == [(0, 3, 0), (1, 3, 1), (2, 3, 2),
                                                              (3, 3, 3)]
    assert capsys.readouterr().out == ""  # the library prints nothing


@pytest.mark.slow  # a fresh process or a sweep: kept out of make test-fast
def test_diverged_points_are_one_line_and_a_summary_column(tmp_path, monkeypatch):
    # every run counts as diverged: its own warning stays out of the sweep's stderr
    monkeypatch.setattr("jacreg.result.DIVERGED_MI", -10.0)
    config = write_config(tmp_path / "config", {"optimize.step": [0.5, 0.25]})
    result = CliRunner().invoke(main, ["sweep", str(config), "-o", str(tmp_path / "out"),
                                       "-j", "1", "-q"])
    assert result.exit_code == 0, result.output
    lines = [line for line in result.output.splitlines() if line]
    assert lines == [f"jacreg: warning: 2 of 2 grid points made the images less similar than "
                     "not moving or left their edges unaligned (diverged in summary.csv; each "
                     f"run.log says which), e.g. {lines[0].rsplit(' ', 1)[1]}"]
    assert [row["diverged"] for row in read_summary(tmp_path / "out")] == ["True", "True"]
    assert (tmp_path / "out" / "index.html").is_file()


def test_sweep_workers_share_the_cores_between_their_kernel_threads(monkeypatch):
    import os

    from jacreg.sweep.execution import _start_worker, kernel_threads

    cores = len(os.sched_getaffinity(0))
    for jobs in (1, 2, 3, 8):
        threads = kernel_threads(jobs)
        assert threads >= 1 and (threads * jobs <= cores or threads == 1)
    assert kernel_threads(1) == cores
    monkeypatch.delenv("NUMBA_NUM_THREADS", raising=False)
    import signal

    previous = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        _start_worker(3)
        assert os.environ["NUMBA_NUM_THREADS"] == "3"
    finally:
        signal.signal(signal.SIGINT, previous[0])
        signal.signal(signal.SIGTERM, previous[1])
