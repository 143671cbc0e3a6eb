"""The registration methods, one registry: a method's name becomes its function here only.

Every method has one signature,

    method(reference, matching, config, *, ground_truth=None, callback=None) -> Registration

with the validated pair (float64 on [0, 1]), the resolved :class:`~jacreg.config.RunConfig`,
an optional known field and an optional progress callback (:class:`jacreg.schedule.Event`).
:func:`register` checks the inputs and dispatches through :data:`METHODS` once. Adding a
method is one such function and one entry in :data:`METHODS` (plus its name in the
config's ``Method`` literal, which a test keeps equal to these keys).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import Any

import numpy as np

from ..config import RunConfig, resolve
from ..errors import ConfigError
from ..io import check_field, check_pair
from ..result import Registration
from ..schedule import Callback
from .baselines import demons_flow, dis_flow, farneback_flow, register_flow
from .jacobian import register_jacobian

#: A registration method (see the module docstring for the signature).
Method = Callable[..., Registration]

#: Every ``method:`` value of the config and its function.
METHODS: dict[str, Method] = {
    "jacobian": register_jacobian,
    "opencv-dis": functools.partial(register_flow, dis_flow),
    "opencv-farneback": functools.partial(register_flow, farneback_flow),
    "simpleitk-demons": functools.partial(register_flow, demons_flow),
}


def register(
    reference: np.ndarray,
    matching: np.ndarray,
    config: RunConfig | dict[str, Any] | None = None,
    *,
    ground_truth: np.ndarray | None = None,
    progress: bool = False,
    callback: Callback | None = None,
) -> Registration:
    """Register ``matching`` onto ``reference`` with the method of ``config.method``.

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W)
        Gray images, scaled to [0, 1] by type or data range (:func:`jacreg.io.unit_scale`).
    config : RunConfig or dict, optional
        A resolved config, or a mapping of (nested or dotted) overrides of the
        defaults, e.g. ``{"mode": "local-rigid", "preset": "thesis"}``.
    ground_truth : ndarray, shape (H, W, 2), optional
        Known field with ``reference(x) = matching(x + u(x))``; adds EPE metrics.
    progress : bool
        Show a tqdm progress bar on stderr (built outside the library's numerics,
        by :mod:`jacreg._progress`, and attached to the callback).
    callback : callable, optional
        Called with each progress :class:`~jacreg.schedule.Event` of the run
        (cycle start, iteration end, cycle end); baselines report none.

    Returns
    -------
    Registration

    Examples
    --------
    >>> import numpy as np, jacreg
    >>> y, x = np.mgrid[0:32, 0:32]
    >>> ref = np.exp(-((x - 15) ** 2 + (y - 16) ** 2) / 40.0)
    >>> mat = np.exp(-((x - 16) ** 2 + (y - 16) ** 2) / 40.0)
    >>> result = jacreg.register(ref, mat, {"preprocess.blur.count": 4})
    >>> result.warped.shape
    (32, 32)
    >>> bool(np.allclose(result.warp(mat), result.warped))
    True
    """
    if not isinstance(config, RunConfig):
        config = as_config(config)
    reference, matching = check_pair(reference, matching)
    if ground_truth is not None:
        ground_truth = check_field(ground_truth, reference.shape)
    method = METHODS[config.method]
    if not progress:
        return method(reference, matching, config, ground_truth=ground_truth, callback=callback)
    from .._progress import progress_bar

    with progress_bar(callback) as report:
        return method(reference, matching, config, ground_truth=ground_truth, callback=report)


def as_config(overrides: dict[str, Any] | None) -> RunConfig:
    """A :class:`RunConfig` from nested and/or dotted overrides of the defaults."""
    if isinstance(overrides, (str, os.PathLike)):
        raise ConfigError(f"register() takes a RunConfig or a mapping of config keys, not the "
                          f"path {str(overrides)!r}; read a file with jacreg.load_config(path)")
    if overrides is not None and not isinstance(overrides, dict):
        raise ConfigError(f"register() takes a RunConfig or a mapping of config keys, "
                          f"not {type(overrides).__name__}")
    overrides = dict(overrides or {})
    dotted = {k: v for k, v in overrides.items() if "." in k}
    nested = {k: v for k, v in overrides.items() if "." not in k}
    return resolve(nested, dotted)
