"""The paper's controller constants, importable without JAX (the robot-side runtime uses them)."""

MODES = {"pid": 0, "mtte": 1, "proposed": 2}
"""Controller modes: Case 1 (PID), Case 2 (conventional MTTE), Case 3 (proposed)."""

PAPER_GAINS = (-120.0, -15.0, -15.0, -1.2)
"""``[K_Pθ, K_Dθ, K_Pv, K_Iv]`` of the paper's simulations (§4)."""

PAPER_YAW_GAINS = (2.0, 10.0)
"""Yaw-rate PI gains ``[K_Pψ, K_Iψ]`` (N·m·s/rad, N·m/rad); the paper does not give them."""

PAPER_ETA_THRESHOLD = 0.1
PAPER_ALPHA = 1.0
CONTROL_PERIOD = 1e-3

MTT_SLEW_RATE = 200.0
"""N·m/s: headroom of the MTT limit on a gripping surface (see ``controller`` docstring)."""

PLAIN_SWITCHING = {"release_ratio": 1.0, "indicator_time_constant": 0.0, "blend_width": 0.0,
                   "friction_gain": 0.0, "demand_gain": 0.0, "friction_time_constant": 0.05}
"""The paper's plain on-off switch: the defaults of ``controller.SwitchingParams`` and of a
frozen file's ``switching`` section (no hysteresis, no indicator filter, no blend, a constant η*;
μ̂ low-passed with 50 ms)."""

FALL_ANGLE_DEG = 50.0
"""The paper's cut-off: the robot has fallen (and the battery is cut) beyond this pitch."""
