"""Time and failure constants that the plants and the closed loop use, importable without JAX.

They sit below :mod:`twipjax.control` so that :mod:`twipjax.dynamics` never imports a controller;
:mod:`twipjax.control.defaults` re-exports them.
"""

CONTROL_PERIOD = 1e-3
"""s: the paper's control period (1 kHz); the closed loop steps the plant once per period."""

FALL_ANGLE_DEG = 50.0
"""The paper's cut-off: the robot has fallen (and the battery is cut) beyond this pitch."""
