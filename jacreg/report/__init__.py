"""What a run shows and leaves behind: the output folder and its pictures (internal).

:mod:`.folder` writes a run's folder; the pictures are split by subject into
:mod:`.images`, :mod:`.mesh`, :mod:`.curves` and :mod:`.field`; :mod:`.montage`
draws a sweep's tables and :mod:`.csp` the continuous scatterplot. All use
matplotlib's object API (``Figure`` on an Agg canvas), never ``matplotlib.use``
or pyplot, so importing jacreg leaves a notebook's backend alone.
"""
