"""The progress bars of the CLI and of ``progress=True``: tqdm on the library's callbacks.

The library draws nothing; the driver reports :class:`jacreg.schedule.Event` s and
a sweep :class:`jacreg.sweep.SweepProgress`. This module turns them into tqdm bars
on stderr: a step per cycle with the iteration and SAD every 10 iterations, and a
step per grid point with the count of failures.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator

from .schedule import Callback, Event, Stage

#: The bar's figures are refreshed every this many iterations (drawing costs time).
REFRESH_EVERY = 10


@contextlib.contextmanager
def progress_bar(forward: Callback | None = None) -> Iterator[Callback]:
    """A callback that draws a tqdm bar on stderr (closed on leaving), then calls ``forward``."""
    from tqdm.auto import tqdm

    bar = None
    try:
        def report(event: Event) -> None:
            nonlocal bar
            if bar is None:
                bar = tqdm(total=event.cycles, desc="jacreg", unit="cycle", leave=False,
                           dynamic_ncols=True)
            _draw(bar, event)
            if forward is not None:
                forward(event)

        yield report
    finally:
        if bar is not None:
            bar.close()


def _draw(bar, event: Event) -> None:
    """Show ``event`` on ``bar``."""
    if event.stage is Stage.CYCLE_START:
        size = f" at 1/{event.factor} size" if event.factor > 1 else ""
        bar.set_description(f"cycle {event.cycle + 1}/{event.cycles} blur {event.blur}{size}")
    elif event.stage is Stage.ITERATION_END:
        if event.record.iteration % REFRESH_EVERY == 0:
            bar.set_postfix(it=event.record.iteration, sad=f"{event.record.sad:.3g}",
                            refresh=False)
            bar.refresh()
    else:
        bar.update(1)


@contextlib.contextmanager
def sweep_bar(forward: Callable | None = None, desc: str = "sweep",
              unit: str = "run") -> Iterator[Callable]:
    """A callback drawing a sweep's bar over grid points (closed on leaving), then ``forward``."""
    from tqdm import tqdm

    bar = None
    try:
        def report(progress) -> None:
            nonlocal bar
            if bar is None:
                bar = tqdm(total=progress.total, initial=progress.done, desc=desc, unit=unit,
                           file=sys.stderr, dynamic_ncols=True)
            else:
                bar.set_postfix(failed=progress.failed, refresh=False)
                bar.update(progress.done - bar.n)
            if forward is not None:
                forward(progress)

        yield report
    finally:
        if bar is not None:
            bar.close()
