"""Studies and tuning on the closed loop of :mod:`twipjax.sim` (pure functions, no I/O).

:mod:`~twipjax.optimize.reproduce` runs the paper's scenario × controller grid
(:mod:`~twipjax.optimize.outcomes` and :mod:`~twipjax.optimize.paper_outcomes` score it against
the paper); :mod:`~twipjax.optimize.monte_carlo` and :mod:`~twipjax.optimize.sensor_tolerance`
are robustness studies, :mod:`~twipjax.optimize.adversary` a worst-case surface search and
:mod:`~twipjax.optimize.switching` the limiter's chattering metrics.
:mod:`~twipjax.optimize.tuning` tunes the controller by gradient through the smooth relaxation,
with :mod:`~twipjax.optimize.gradient_estimators` and :mod:`~twipjax.optimize.evolution` as
alternative estimators and searchers.
"""
