"""The numerical core: numpy, scipy and OpenCV only (no config schema, I/O, reports or CLI).

Modules, from the bottom up: ``settings`` (plain frozen settings),
``sampling`` (gradients, bilinear sampling, row bands), ``objectives``
(:data:`~jacreg.core.objectives.OBJECTIVES`), ``nullset``, ``mesh``,
``regularizers`` (:data:`~jacreg.core.regularizers.REGULARIZERS`),
``couplings`` (:data:`~jacreg.core.couplings.COUPLINGS`), ``optimizer`` (the
cycle loop), ``preprocess``, ``pyramid`` (levels) and ``metrics``. All of it is
internal: the public API is :mod:`jacreg`.
"""
