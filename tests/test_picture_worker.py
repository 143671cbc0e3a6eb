"""The picture worker of ``jacreg run``: same pictures, failures and deaths handled in the main."""

from __future__ import annotations

import dataclasses
import logging
import os
import pickle
import signal

import pytest

from jacreg.errors import JacregWarning
from jacreg.report import worker as worker_module
from jacreg.report.folder import write_pictures, write_result
from jacreg.report.worker import PictureWorker, WorkerGone, job, pictures_only, worker_count

from .test_pictures import DATA_PNGS, PICTURES_ALL, synthetic_result


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def _log() -> tuple[logging.Logger, _Lines]:
    log = logging.getLogger(f"test.worker.{id(object())}")
    log.propagate = False
    lines = _Lines()
    log.addHandler(lines)
    return log, lines


@pytest.fixture
def worker():
    started = PictureWorker.start()
    assert started is not None
    yield started
    started.stop()


def _run_queue(monkeypatch, tmp_path, running: int, load: float = 0.2) -> None:
    """A ``/proc/loadavg`` whose run queue holds ``running`` tasks (this one included)."""
    path = tmp_path / "loadavg"
    path.write_text(f"{load:.2f} {load:.2f} {load:.2f} {running}/300 12345\n", encoding="ascii")
    monkeypatch.setattr(worker_module, "LOADAVG", str(path))
    monkeypatch.setattr(worker_module, "RUN_QUEUE_PAUSE_S", 0.0)


@pytest.fixture
def idle(monkeypatch, tmp_path):
    """An idle machine of 2 cores, whatever the test machine's load."""
    monkeypatch.setattr(worker_module.os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(worker_module.os, "getloadavg", lambda: (0.2, 0.2, 0.2))
    _run_queue(monkeypatch, tmp_path, 1)


def test_a_worker_is_for_large_enough_images(monkeypatch, idle):
    monkeypatch.delenv(worker_module.ENVIRONMENT, raising=False)
    assert worker_count((128, 128), "all") == worker_count((1000, 20), "basic") == 1
    assert worker_count((127, 128), "all") == 0  # a registration too short to hide its start
    assert worker_count((512, 512), "none") == 0  # nothing to draw
    assert worker_count((2049, 2048), "all") == 0  # a copy of the result costs too much
    monkeypatch.setenv(worker_module.ENVIRONMENT, "0")
    assert worker_count((512, 512), "all") == 0


def test_no_worker_when_no_core_is_free(monkeypatch, tmp_path, idle):
    monkeypatch.delenv(worker_module.ENVIRONMENT, raising=False)
    assert worker_module.core_free()
    _run_queue(monkeypatch, tmp_path, 2)
    assert worker_module.busy_cores() == 1.0  # the reading process is not counted
    assert worker_module.core_free()  # the registration's core and a free one
    _run_queue(monkeypatch, tmp_path, 3)
    assert not worker_module.core_free()
    assert worker_count((512, 512), "all") == 0
    monkeypatch.setenv(worker_module.ENVIRONMENT, "1")  # whatever the load
    assert worker_count((512, 512), "all") == 1
    assert worker_count((64, 64), "all") == 0  # but not for small images


def test_the_run_queue_decides_not_the_lagging_load_average(monkeypatch, tmp_path, idle):
    # right after heavy work: the 1-minute average still high, nothing running now
    _run_queue(monkeypatch, tmp_path, 1, load=3.5)
    monkeypatch.setattr(worker_module.os, "getloadavg", lambda: (3.5, 3.0, 2.0))
    assert worker_module.core_free()
    # a heavy job that has just started: the average still low, two tasks running
    _run_queue(monkeypatch, tmp_path, 3, load=0.1)
    monkeypatch.setattr(worker_module.os, "getloadavg", lambda: (0.1, 0.1, 0.1))
    assert not worker_module.core_free()


def test_without_a_run_queue_the_load_average_decides(monkeypatch, tmp_path, idle):
    monkeypatch.setattr(worker_module, "LOADAVG", str(tmp_path / "missing"))
    assert worker_module.busy_cores() is None
    monkeypatch.setattr(worker_module.os, "getloadavg", lambda: (1.2, 0.2, 0.2))
    assert worker_module.core_free()
    monkeypatch.setattr(worker_module.os, "getloadavg", lambda: (1.6, 3.0, 3.0))
    assert not worker_module.core_free()
    (tmp_path / "garbled").write_text("1.0 1.0\n", encoding="ascii")
    monkeypatch.setattr(worker_module, "LOADAVG", str(tmp_path / "garbled"))
    assert worker_module.busy_cores() is None


def test_no_worker_where_no_process_can_start(monkeypatch):
    monkeypatch.setattr(worker_module.sys, "executable", "/nonexistent/python")
    assert PictureWorker.start() is None
    assert worker_module.start_workers(1) == []  # and the pictures are drawn in-process


def test_two_parts_share_the_pictures_without_overlap_and_by_cost():
    from jacreg.report.pictures import PICTURE_COST, parts_of, picture_jobs

    names = [names for names, _ in picture_jobs(synthetic_result(16))]
    owners = parts_of(names, 2)
    assert sorted(set(owners)) == [0, 1]
    assert parts_of(names, 1) == [0] * len(names)
    shares = list(zip(names, owners, strict=True))
    cost = [sum(PICTURE_COST.get(n[0], 0.25) for n, o in shares if o == part) for part in (0, 1)]
    # the two costliest go to different parts, and the parts end within one cheap job
    csp, sad = names.index(("csp.png",)), names.index(("sad.png",))
    assert owners[csp] != owners[sad]
    assert abs(cost[0] - cost[1]) <= max(PICTURE_COST.values()) / 2
    assert parts_of(names, 2) == owners  # both processes compute the same shares


def test_greedy_shares_put_each_job_on_the_least_loaded_part():
    from jacreg.report.pictures import parts_of

    jobs = [("csp.png",), ("grid.png",), ("sad.png",), ("field.png",)]
    # costs 1.23, 0.22, 0.96, 0.24: csp -> 0, sad -> 1, field -> 1, grid -> 1
    assert parts_of(jobs, 2) == [0, 1, 1, 1]
    assert parts_of([], 2) == []


def test_the_worker_is_sent_only_what_the_pictures_draw(tmp_path):
    result = synthetic_result(16)
    positions = [result.final + cycle for cycle in range(10)]
    result = dataclasses.replace(result, cycle_positions=positions)
    sent = pictures_only(result)
    assert sent.cycle_positions == [] and sent.det_initial is None
    assert len(sent.cycle_classes) == len(sent.cycle_crossings) == 1
    assert sent.cycle_crossings[-1] is result.cycle_crossings[-1]
    assert len(result.cycle_positions) == 10  # the result itself is untouched
    saved = len(pickle.dumps(result)) - len(job(tmp_path, result))
    assert saved > 10 * result.final.nbytes


@pytest.mark.slow
def test_the_worker_draws_the_same_pictures_as_the_main_process(tmp_path, worker):
    result = synthetic_result(24)  # all pictures: the worker draws them in two processes
    here, there = tmp_path / "here", tmp_path / "there"
    here.mkdir()
    there.mkdir()
    assert write_pictures(here, result) == []
    worker.submit(job(there, result))
    assert write_pictures(there, result, workers=[worker]) == []
    names = {p.name for p in there.iterdir()}
    assert names == {p.name for p in here.iterdir()} == PICTURES_ALL | DATA_PNGS
    for name in names:  # drawn by the same code from the same arrays: the same bytes
        assert (there / name).read_bytes() == (here / name).read_bytes(), name


@pytest.mark.slow
def test_a_picture_failing_in_the_worker_is_skipped_and_warned_here(tmp_path, worker):
    result = dataclasses.replace(synthetic_result(24, "basic"), history=[])  # no sad.png
    log, lines = _log()
    worker.submit(job(tmp_path, result))
    with pytest.warns(JacregWarning, match=r"picture sad\.png skipped: \w+Error"):
        skipped = write_pictures(tmp_path, result, log, workers=[worker])
    assert skipped == ["sad.png"]
    assert not (tmp_path / "sad.png").exists()
    assert (tmp_path / "grid.png").is_file()
    assert any("sad.png skipped" in line for line in lines.lines)


@pytest.mark.slow
def test_a_worker_that_dies_leaves_the_pictures_to_the_main_process(tmp_path, worker):
    result = synthetic_result(24, "basic")
    log, lines = _log()
    os.kill(worker.pid, signal.SIGKILL)
    write_result(tmp_path, result, log, [worker])  # sending or waiting finds it dead
    names = {p.name for p in tmp_path.iterdir()}
    assert {"difference_before.png", "difference.png", "grid.png", "sad.png"} <= names
    assert {"metrics.json", "nodes.npz", "sad.csv", "config.yaml"} <= names
    assert result.metrics["pictures_skipped"] == []
    assert any(line.startswith("picture worker:") and "main process" in line
               for line in lines.lines)
    with pytest.raises(WorkerGone):  # and it stays gone
        worker.failures()


def test_run_experiment_starts_no_worker_unless_asked(write_config, tmp_path, monkeypatch, idle):
    from jacreg.run import run_experiment

    from .conftest import FAST, sample_paths

    def refuse() -> None:
        raise AssertionError("the library started a picture worker")

    monkeypatch.setattr(worker_module, "MIN_PIXELS", 1)  # a worker would be wanted here
    monkeypatch.setattr(PictureWorker, "start", staticmethod(refuse))
    monkeypatch.setattr("jacreg.report.folder.write_pictures", lambda *args, **kwargs: [])
    config = write_config({**sample_paths("phantom_rot05"), **FAST,
                           "output": {"pictures": "basic", "report": False}})
    folder, _ = run_experiment(config, tmp_path / "out", progress=False)
    assert (folder / "metrics.json").is_file()


@pytest.mark.slow
def test_jacreg_run_with_the_worker_writes_the_folder_it_writes_without(write_config, tmp_path,
                                                                       monkeypatch, idle):
    from click.testing import CliRunner

    from jacreg.cli import main

    from .conftest import FAST, sample_paths

    config = str(write_config({**sample_paths("phantom_rot05"), **FAST}))
    monkeypatch.setattr(worker_module, "MIN_PIXELS", 1)  # a worker for the 32 px pair too
    started = []

    def start_workers(count):
        started.extend(worker_module.start_workers(count))
        return started[-count:] if count else []

    monkeypatch.setattr("jacreg.run.start_workers", start_workers)
    folders = {}
    for setting in ("1", "0"):
        monkeypatch.setenv(worker_module.ENVIRONMENT, setting)
        folders[setting] = tmp_path / f"out{setting}"
        ran = CliRunner().invoke(main, ["run", config, "-o", str(folders[setting]), "-q"])
        assert ran.exit_code == 0 and ran.output == "", ran.output
    assert len(started) == 1  # one worker, for the first run only
    log = (folders["1"] / "run.log").read_text()
    assert "picture worker" not in log  # drawn by the worker, not by the fallback
    pictures = sorted(p.name for p in folders["0"].glob("*.png"))
    assert sorted(p.name for p in folders["1"].glob("*.png")) == pictures
    assert set(pictures) >= PICTURES_ALL | DATA_PNGS
    for name in pictures:
        assert (folders["1"] / name).read_bytes() == (folders["0"] / name).read_bytes(), name


@pytest.mark.slow
def test_the_worker_imports_the_main_process_jacreg_not_one_in_the_working_folder(
        tmp_path, monkeypatch):
    # a `jacreg` folder where the user runs the command (an older checkout, say) would come
    # first on the worker's path under `python -m`: the worker must take the package the main
    # process runs, and say nothing on the user's screen either way
    decoy = tmp_path / "jacreg"
    decoy.mkdir()
    (decoy / "__init__.py").write_text("raise ImportError('the decoy jacreg was imported')\n")
    monkeypatch.chdir(tmp_path)
    result = synthetic_result(24, "basic")
    folder = tmp_path / "out"
    folder.mkdir()
    worker = PictureWorker.start()
    try:
        worker.submit(job(folder, result))
        assert worker.failures() == []  # WorkerGone if it imported the decoy and died
    finally:
        worker.stop()
        worker.stop()  # safe to repeat: the reaped worker's group is not signalled again
    assert {p.name for p in folder.iterdir()} >= {"sad.png"}
