"""twipjax: differentiable, batched simulation and anti-slip control of two-wheeled inverted
pendulum (TWIP) robots on slippery ground, in JAX.

Subpackages: :mod:`twipjax.dynamics` (plant models, surfaces, linear analysis),
:mod:`twipjax.control` (sensors, estimators, controllers) and :mod:`twipjax.optimize` (losses,
studies, tuning).
"""

__version__ = "0.1.0"
