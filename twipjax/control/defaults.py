"""The paper's controller constants, importable without JAX (the robot-side runtime uses them)."""

from twipjax.dynamics.constants import CONTROL_PERIOD, FALL_ANGLE_DEG  # noqa: F401  (re-exported)

MODES = {"pid": 0, "mtte": 1, "proposed": 2}
"""Controller modes: Case 1 (PID), Case 2 (conventional MTTE), Case 3 (proposed)."""

PAPER_GAINS = (-120.0, -15.0, -15.0, -1.2)
"""``[K_Pθ, K_Dθ, K_Pv, K_Iv]`` of the paper's simulations (§4)."""

PAPER_YAW_GAINS = (2.0, 10.0)
"""Yaw-rate PI gains ``[K_Pψ, K_Iψ]`` (N·m·s/rad, N·m/rad); the paper does not give them."""

PAPER_ETA_THRESHOLD = 0.1
PAPER_ALPHA = 1.0

MTT_SLEW_RATE = 200.0
"""N·m/s: headroom of the MTT limit on a gripping surface (see ``controller`` docstring)."""

PLAIN_SWITCHING = {"release_ratio": 1.0, "indicator_time_constant": 0.0, "blend_width": 0.0,
                   "friction_gain": 0.0, "demand_gain": 0.0, "friction_time_constant": 0.05}
"""The paper's plain on-off switch: the defaults of ``controller.SwitchingParams`` and of a
frozen file's ``switching`` section (no hysteresis, no indicator filter, no blend, a constant η*;
μ̂ low-passed with 50 ms)."""

WHEEL_RATE_SOURCES = {"gyro": 0, "pitch_difference": 1}
"""How the controller reconstructs the absolute wheel rate ω from the relative encoders:

* ``gyro`` (default): ``ω = Δφ_rel / dt + θ̇_gyro``. The pitch *angle* never enters ω or ω̇, so
  attitude noise is not differentiated (ω̇ = Δ²φ_rel / dt² + Δθ̇_gyro / dt).
* ``pitch_difference`` (the earlier twipjax law, kept as an option): ``ω = (Δφ_rel + Δθ) / dt``;
  white pitch noise σ reaches ω̇ as ≈ 2.4 σ / dt² (≈ 2400 rad/s² at σ = 1 mrad, dt = 1 ms).
"""

ENCODER_PERIOD = 6.283185307179586
"""rad: the controller unwraps encoder increments modulo this period (2π: an absolute encoder that
wraps every revolution, and any counter that overflows after a whole number of revolutions; 0: no
unwrapping). Valid while the wheel turns by less than half a period per control period."""

MAX_SCHEDULE_KNOTS = 64
"""Largest number of knots per axis of a gain schedule (``control.schedule``, frozen files v4)."""
SCHEDULE_SPEED_RANGE = (-100.0, 100.0)
"""m/s: where a gain schedule's speed knots may lie (beyond, a value is a typing error)."""
SCHEDULE_FRICTION_RANGE = (0.0, 10.0)
"""Where a gain schedule's friction-in-use knots μ̂ may lie."""

RESIDUAL_FEATURES = ("pitch", "pitch_rate", "velocity_error", "velocity_integral", "indicator",
                     "limiter", "tau_max", "tau")
"""The residual MLP's input features, in order (``control.residual``; frozen files' ``residual``
section must list exactly these)."""
MAX_RESIDUAL_HIDDEN = 4096
"""Largest hidden width H of a frozen residual MLP (beyond, a file is refused)."""
