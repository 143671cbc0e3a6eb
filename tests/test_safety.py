"""Output safety: --force, locking, SIGTERM, OS errors, the sweep's exit status (issue 11)."""

import csv
import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from jacreg import outputs
from jacreg.cli import main

from .conftest import FAST, sample_paths

JACREG = [sys.executable, "-m", "jacreg"]
#: Settings that keep a run going until it is stopped from outside.
ENDLESS = {"stop": {"max_iterations": 1_000_000, "patience": 1_000_000, "tol": 0.0},
           "multiscale": {"enabled": False}}


def _write(path: Path, data: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def _run_config(path: Path, **extra) -> Path:
    return _write(path, {**sample_paths("phantom_rot05"), **FAST, **extra})


def _jacreg(*args, cwd: Path, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([*JACREG, *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          timeout=120, **kwargs)


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def _wait_for(predicate, seconds: float = 60.0) -> None:
    deadline = time.monotonic() + seconds
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("timed out waiting")
        time.sleep(0.05)


def _dead_pid() -> int:
    child = subprocess.Popen(["true"])
    child.wait()
    return child.pid


@pytest.fixture
def runner(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return CliRunner()


# ---------------------------------------------------------------------------
# item 1: --force replaces only what jacreg wrote, never a protected folder


@pytest.mark.slow
def test_force_never_replaces_a_folder_with_inputs_or_foreign_files(tmp_path):
    data = tmp_path / "d"
    config = _run_config(data / "c.yaml")
    (data / "notes.txt").write_text("mine")
    before = sorted(p.name for p in data.iterdir())
    done = _jacreg("run", config, "-o", data, "--force", "-q", cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr.startswith("jacreg: error: ") and done.stderr.count("\n") == 1
    assert "contains the input" in done.stderr and "Traceback" not in done.stderr
    assert sorted(p.name for p in data.iterdir()) == before
    for protected in (".", str(tmp_path), "/"):  # the current folder, an ancestor, the root
        done = _jacreg("run", config, "-o", protected, "--force", "-q", cwd=data)
        assert done.returncode == 2 and "--force" not in done.stderr, done.stderr
    assert sorted(p.name for p in data.iterdir()) == before


@pytest.mark.slow
def test_force_rules_for_run_folders(runner, tmp_path, monkeypatch):
    config = str(_run_config(tmp_path / "c.yaml"))
    out = tmp_path / "out"
    assert runner.invoke(main, ["run", config, "-o", "out", "-q"]).exit_code == 0
    stamp = json.loads((out / ".jacreg").read_text())
    assert stamp["kind"] == "run" and stamp["jacreg_version"]
    again = runner.invoke(main, ["run", config, "-o", "out", "-q"])
    assert again.exit_code == 2 and "use --force" in again.output
    assert runner.invoke(main, ["run", config, "-o", "out", "-q", "--force"]).exit_code == 0
    (out / "notes.txt").write_text("mine")
    for flags in ([], ["--force"]):
        refused = runner.invoke(main, ["run", config, "-o", "out", "-q", *flags])
        assert refused.exit_code == 2 and "'notes.txt'" in refused.output
        assert "use --force" not in refused.output
    assert (out / "notes.txt").read_text() == "mine"
    unstamped = tmp_path / "unstamped"
    unstamped.mkdir()
    (unstamped / "metrics.json").write_text("{}")
    refused = runner.invoke(main, ["run", config, "-o", "unstamped", "-q", "--force"])
    assert refused.exit_code == 2 and "no .jacreg stamp" in refused.output
    # a run folder of a jacreg from before the stamp: its metrics.json names the version and it
    # holds only run outputs, so --force may replace it; one foreign file keeps it safe
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "metrics.json").write_text('{"jacreg_version": "0.1.0"}')
    (legacy / "warped.png").write_bytes(b"")
    (legacy / "notes.txt").write_text("mine")
    refused = runner.invoke(main, ["run", config, "-o", "legacy", "-q", "--force"])
    assert refused.exit_code == 2 and (legacy / "notes.txt").exists()
    (legacy / "notes.txt").unlink()
    assert runner.invoke(main, ["run", config, "-o", "legacy", "-q", "--force"]).exit_code == 0
    assert outputs.stamp_kind(legacy) == "run"
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    refused = runner.invoke(main, ["run", config, "-o", str(home), "-q", "--force"])
    assert refused.exit_code == 2 and "home folder" in refused.output
    empty = tmp_path / "empty"
    empty.mkdir()
    assert runner.invoke(main, ["run", config, "-o", "empty", "-q"]).exit_code == 0


def test_output_folder_naming_a_file_is_never_deleted(runner, tmp_path):
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    config = str(_run_config(tmp_path / "c.yaml", output={"folder": str(target)}))
    refused = runner.invoke(main, ["run", config, "-q", "--force"])
    assert refused.exit_code == 2 and "not a folder" in refused.output
    assert target.read_text() == "keep me"
    assert _hidden(tmp_path) == []


@pytest.mark.slow
def test_sweep_force_only_into_its_own_folder(runner, tmp_path):
    config = str(_write(tmp_path / "s.yaml", {**sample_paths("phantom_rot05"), **FAST,
                                              "sweep": {"optimize.step": [0.25]}}))
    assert runner.invoke(main, ["sweep", config, "-o", "out", "-q", "-j", "1"]).exit_code == 0
    assert outputs.stamp_kind(tmp_path / "out") == "sweep"
    assert outputs.stamp_kind(tmp_path / "out" / "step-0.25") == "run"
    forced = runner.invoke(main, ["sweep", config, "-o", "out", "-q", "-j", "1", "--force"])
    assert forced.exit_code == 0, forced.output
    (tmp_path / "out" / "mine").mkdir()
    refused = runner.invoke(main, ["sweep", config, "-o", "out", "-q", "-j", "1", "--force"])
    assert refused.exit_code == 2 and "'mine'" in refused.output
    refused = runner.invoke(main, ["sweep", config, "-o", ".", "-q", "--force"])
    assert refused.exit_code == 2 and "current folder" in refused.output


# ---------------------------------------------------------------------------
# item 2: one jacreg process per output folder


@pytest.mark.slow
def test_a_locked_output_folder_is_refused_at_once(tmp_path):
    config = _run_config(tmp_path / "c.yaml")
    sweep_config = _write(tmp_path / "s.yaml", {**sample_paths("phantom_rot05"), **FAST,
                                                "sweep": {"optimize.step": [0.25]}})
    with outputs.folder_lock(tmp_path / "out"):
        ran = _jacreg("run", config, "-o", "out", "-q", cwd=tmp_path)
        swept = _jacreg("sweep", sweep_config, "-o", "out", "-q", cwd=tmp_path)
    for done in (ran, swept):
        assert done.returncode == 2
        assert done.stderr == (f"jacreg: error: output folder out is in use by another jacreg "
                               f"process (pid {os.getpid()})\n")
    assert not (tmp_path / "out").exists() and _hidden(tmp_path) == []
    assert _jacreg("run", config, "-o", "out", "-q", cwd=tmp_path).returncode == 0
    assert _hidden(tmp_path) == []  # the owner removed its lock file


# ---------------------------------------------------------------------------
# item 3: SIGTERM like Ctrl-C; stale staging folders of dead processes


@pytest.mark.slow
def test_sigterm_during_run_cleans_up(tmp_path):
    config = _run_config(tmp_path / "c.yaml", **ENDLESS)
    process = subprocess.Popen([*JACREG, "run", str(config), "-o", "out", "-q"], cwd=tmp_path,
                               stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: list(tmp_path.glob(".out.partial-*")))
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 143
    assert stderr == "jacreg: error: terminated; no output folder was completed\n"
    assert not (tmp_path / "out").exists() and _hidden(tmp_path) == []


@pytest.mark.slow
def test_sigterm_during_parallel_sweep_leaves_no_process(tmp_path):
    config = _write(tmp_path / "s.yaml", {**sample_paths("elastic", 64), **ENDLESS,
                                          "sweep": {"optimize.step": [0.1, 0.2, 0.3]}})
    process = subprocess.Popen([*JACREG, "sweep", str(config), "-o", "out", "-q", "-j", "2"],
                               cwd=tmp_path, stderr=subprocess.PIPE, text=True,
                               start_new_session=True)
    out = tmp_path / "out"

    def group_gone() -> bool:  # workers, forkserver and resource tracker share the group
        try:
            os.killpg(process.pid, 0)
        except ProcessLookupError:
            return True
        return False

    try:
        _wait_for(lambda: len(list(out.glob(".*.partial-*"))) == 2)
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=60)
        assert process.returncode == 143
        assert stderr.startswith("jacreg: error: terminated;") and stderr.count("\n") == 1
        _wait_for(group_gone, 10)
    finally:
        if not group_gone():  # a failed test must not leave the sweep's processes running
            os.killpg(process.pid, signal.SIGKILL)
    with (out / "summary.csv").open() as handle:
        assert [row["status"] for row in csv.DictReader(handle)] == ["pending"] * 3
    assert _hidden(out) == [".jacreg"] and _hidden(tmp_path) == []


@pytest.mark.slow
def test_stale_staging_of_dead_processes_is_removed(runner, tmp_path):
    config = str(_run_config(tmp_path / "c.yaml"))
    host, dead = outputs._host(), _dead_pid()
    stale = [tmp_path / f".out.partial-{host}-{dead}-abc_1234",
             tmp_path / f".out.old-{host}-{dead}-def_5678"]
    live = [tmp_path / f".out.partial-{host}-{os.getpid()}-live1234",
            tmp_path / f".out.partial-otherhost-{dead}-remote12"]  # a pid of another host
    for folder in stale + live:
        folder.mkdir()
        (folder / "metrics.json").write_text("{}")
    assert runner.invoke(main, ["run", config, "-o", "out", "-q"]).exit_code == 0
    assert all(not folder.exists() for folder in stale)
    assert all(folder.is_dir() for folder in live)


# ---------------------------------------------------------------------------
# item 4: OS errors become one line naming the path and the reason


def test_disk_full_while_writing_is_one_line_and_leaves_nothing(runner, tmp_path, monkeypatch):
    import jacreg.run

    def full_disk(folder, result, log, workers=()):
        (folder / "sad.csv").write_text("half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(folder / "nodes.npz"))

    monkeypatch.setattr(jacreg.run, "write_result", full_disk)
    config = str(_run_config(tmp_path / "c.yaml"))
    failed = runner.invoke(main, ["run", config, "-o", "out", "-q"])
    assert failed.exit_code == 1
    assert failed.output.startswith("jacreg: error: cannot write output folder out: ")
    assert "nodes.npz: No space left on device" in failed.output
    assert failed.output.count("\n") == 1 and "Traceback" not in failed.output
    assert not (tmp_path / "out").exists() and _hidden(tmp_path) == []


def test_read_only_folder_is_exit_2(runner, tmp_path, monkeypatch):
    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(kwargs.get("dir")))

    monkeypatch.setattr(outputs.tempfile, "mkdtemp", read_only)
    config = str(_run_config(tmp_path / "c.yaml"))
    failed = runner.invoke(main, ["run", config, "-o", "out", "-q"])
    assert failed.exit_code == 2
    assert failed.output.strip() == (f"jacreg: error: cannot write output folder out: "
                                     f"{Path('.')}: Read-only file system")
    assert _hidden(tmp_path) == []


@pytest.mark.slow
def test_failed_swap_keeps_the_old_folder(runner, tmp_path, monkeypatch):
    config = str(_run_config(tmp_path / "c.yaml"))
    assert runner.invoke(main, ["run", config, "-o", "out", "-q"]).exit_code == 0
    old = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()}
    real_replace = os.replace

    def busy(source, target):
        if ".partial-" in str(source) and Path(target).name == "out":
            raise OSError(errno.EBUSY, os.strerror(errno.EBUSY), str(target))
        real_replace(source, target)

    monkeypatch.setattr(outputs.os, "replace", busy)
    failed = runner.invoke(main, ["run", config, "-o", "out", "-q", "--force"])
    assert failed.exit_code == 2 and "Device or resource busy" in failed.output
    assert {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()} == old
    assert _hidden(tmp_path) == []


# ---------------------------------------------------------------------------
# item 9: a sweep with a failed grid point exits 1


@pytest.mark.slow
def test_sweep_with_a_failed_point_exits_1_even_quiet(runner, tmp_path):
    config = str(_write(tmp_path / "s.yaml", {**sample_paths("phantom_rot05"), **FAST,
                                              "sweep": {"optimize.step": [0.25, -1.0]}}))
    done = runner.invoke(main, ["sweep", config, "-o", "out", "-q", "-j", "1"])
    assert done.exit_code == 1
    assert done.output == "jacreg: error: 1 of 2 grid points failed; see out/summary.csv\n"
    with (tmp_path / "out" / "summary.csv").open() as handle:
        assert [row["status"] for row in csv.DictReader(handle)] == ["finished", "failed"]
