"""The result type, the methods registry, the history schema and the progress events."""

from __future__ import annotations

import ast
import typing
from pathlib import Path

import numpy as np
import pytest

import jacreg
from jacreg import config as config_module
from jacreg.methods import METHODS
from jacreg.result import HISTORY_COLUMNS, Registration, RegistrationResult, history_row
from jacreg.schedule import Stage

from .conftest import FAST

PACKAGE = Path(jacreg.__file__).parent


@pytest.fixture(scope="module")
def jacobian_run():
    """A fast Jacobian run on two smooth blobs shifted by (1.0, 0.5) px."""
    y, x = np.mgrid[0:32, 0:32].astype(float)
    reference = np.exp(-((x - 15) ** 2 + (y - 16) ** 2) / 40.0)
    matching = np.exp(-((x - 16) ** 2 + (y - 16.5) ** 2) / 40.0)
    return jacreg.register(reference, matching, FAST)


def test_registry_keys_equal_the_config_literal():
    assert set(METHODS) == set(typing.get_args(config_module.Method))


def test_old_result_name_is_the_new_type():
    assert RegistrationResult is Registration


def test_warp_of_the_matching_image_reproduces_warped(jacobian_run):
    covered = jacobian_run.rendering.covered
    warped = jacobian_run.warp(jacobian_run.matching)
    assert covered.mean() > 0.8  # most of the image, so the comparison means something
    np.testing.assert_allclose(warped[covered], jacobian_run.warped[covered], atol=1e-6)
    assert np.all(warped[~covered] == 0)


def test_warp_carries_each_colour_channel_like_a_gray_image(jacobian_run):
    gray = jacobian_run.matching.astype(np.float32)
    colour = np.stack([gray, 1 - gray, 0.5 * gray], axis=-1)
    warped = jacobian_run.warp(colour)
    assert warped.shape == (32, 32, 3) and warped.dtype == np.float32
    for channel in range(3):
        np.testing.assert_allclose(warped[..., channel], jacobian_run.warp(colour[..., channel]),
                                   atol=1e-6)


def test_warp_nearest_keeps_only_label_values(jacobian_run):
    labels = np.zeros((32, 32), dtype=np.uint8)
    labels[8:20, 6:18] = 3
    labels[14:28, 16:30] = 7
    warped = jacobian_run.warp(labels, order=0)
    assert warped.dtype == np.uint8
    assert set(np.unique(warped)) <= {0, 3, 7}
    assert (warped == 3).sum() > 50 and (warped == 7).sum() > 50


def test_warp_of_a_baseline_reproduces_its_warped(smooth_pair):
    reference, matching = smooth_pair
    result = jacreg.register(reference, matching, {"method": "opencv-dis"})
    np.testing.assert_allclose(result.warp(matching.astype(np.float32)), result.warped,
                               atol=1e-6)


def test_warp_refuses_an_image_of_another_shape(jacobian_run):
    with pytest.raises(ValueError, match=r"\(32, 32\)"):
        jacobian_run.warp(np.zeros((16, 32)))


def test_history_rows_have_exactly_the_schema(jacobian_run):
    assert all(tuple(row) == HISTORY_COLUMNS for row in jacobian_run.history)
    with pytest.raises(ValueError, match="missing"):
        history_row(cycle=0)


def test_callback_gets_every_stage_in_order(smooth_pair):
    events = []
    result = jacreg.register(*smooth_pair, FAST, callback=events.append)
    starts = [e for e in events if e.stage is Stage.CYCLE_START]
    ends = [e for e in events if e.stage is Stage.CYCLE_END]
    iterations = [e for e in events if e.stage is Stage.ITERATION_END]
    assert len(starts) == len(ends) == len(result.cycles)
    # the schedule's length: the cycles run and the quiet ones skipped after them
    assert starts[0].cycles == len(result.cycles) + sum(len(c.skipped_blurs)
                                                        for c in result.cycles)
    assert [e.blur for e in starts] == [c.blur for c in result.cycles]
    # iteration 0 is the cycle's starting state: logged in sad.csv, not an iteration's end
    assert [e.record.iteration for e in iterations] == [
        row["iteration"] for row in result.history if row["iteration"] > 0]
    assert events[0].stage is Stage.CYCLE_START and events[-1].stage is Stage.CYCLE_END


def _imports(path: Path) -> set[str]:
    """The jacreg modules a source file imports at run time (``if TYPE_CHECKING`` left out)."""
    package = "jacreg." + ".".join(path.relative_to(PACKAGE).with_suffix("").parts)
    parent = package.rsplit(".", 1)[0] if path.name != "__init__.py" else package[:-9]
    names = set()
    tree = ast.parse(path.read_text(encoding="utf-8"))
    runtime = [stmt for stmt in tree.body
               if not (isinstance(stmt, ast.If) and "TYPE_CHECKING" in ast.unparse(stmt.test))]
    for node in (n for stmt in runtime for n in ast.walk(stmt)):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = parent.rsplit(".", node.level - 1)[0] if node.level > 1 else parent
            names.add(f"{base}.{node.module}" if node.module else base)
    return names


def test_result_and_baselines_do_not_import_the_driver_or_the_methods():
    assert not {n for n in _imports(PACKAGE / "result.py")
                if n.startswith(("jacreg.methods", "jacreg.schedule", "jacreg.run",
                                 "jacreg.report", "jacreg.cli", "jacreg.config"))}
    assert "jacreg.schedule" not in _imports(PACKAGE / "methods" / "baselines.py")
    assert not {n for n in _imports(PACKAGE / "schedule.py") if n.startswith("jacreg.methods")}


def _import_graph() -> dict[str, set[str]]:
    """Module -> the jacreg modules it imports anywhere (lazy imports included)."""
    graph = {}
    for path in PACKAGE.rglob("*.py"):
        name = "jacreg." + ".".join(path.relative_to(PACKAGE).with_suffix("").parts)
        name = name.removesuffix(".__init__")
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        edges = set()
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for stmt in tree.body:
            if isinstance(stmt, ast.If) and "TYPE_CHECKING" in ast.unparse(stmt.test):
                continue
            for node in ast.walk(stmt):
                if isinstance(node, ast.ImportFrom) and node.level:
                    base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                    target = f"{base}.{node.module}" if node.module else base
                    # "from . import x" names a submodule when x is one
                    for alias in node.names if not node.module else []:
                        if (PACKAGE.parent / (target + "." + alias.name).replace(".", "/")
                                ).with_suffix(".py").exists():
                            edges.add(f"{target}.{alias.name}")
                    edges.add(target)
        graph[name] = edges - {name}
    return graph


def test_no_import_circle_in_jacreg():
    graph = _import_graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(graph.get(module, ())):
            if state.get(target) == 1:
                raise AssertionError("import circle: " + " -> ".join(path + [target]))
            if target not in state:
                visit(target, path + [target])
        state[module] = 2

    # the package itself re-exports its parts (and is imported before any of them)
    for module in sorted(m for m in graph if m != "jacreg"):
        if module not in state:
            visit(module, [module])


def test_progress_bar_draws_and_forwards_the_events(smooth_pair, capsys):
    events = []
    jacreg.register(*smooth_pair, FAST, progress=True, callback=events.append)
    assert events and events[-1].stage is Stage.CYCLE_END
    assert capsys.readouterr().out == ""  # the bar goes to stderr, the library prints nothing
