"""The three controllers of the paper (Fig. 6), one law with a temperature.

* ``pid`` (Case 1): the baseline — PD on pitch plus PI on velocity.
* ``mtte`` (Case 2): conventional MTTE — the *total* input is limited to ±τ̂_max at all times.
* ``proposed`` (Case 3): only the *velocity* input u_vel is limited to ±τ̂_max, and only while
  the slip indicator η of either wheel exceeds η*; the pitch input always passes unchanged.

Signs and units
---------------
Errors are reference minus measurement and the longitudinal gains are **negative** (§2.2)::

    u_pitch = K_Pθ (0 − θ) + K_Dθ (0 − θ̇)                        N·m
    u_vel   = K_Pv (V_ref − V) + K_Iv ∫(V_ref − V) dt,  V = r ω̄  N·m  (ω̄ mean of both wheels)
    u_yaw   = K_Pψ (ψ̇_ref − ψ̇) + K_Iψ ∫(ψ̇_ref − ψ̇) dt          N·m  (yaw gains positive)
    τ_L = τ/2 − u_yaw/2,   τ_R = τ/2 + u_yaw/2

τ is the total longitudinal torque; the MTT limit acts on it (or on u_vel) and so is shared
equally by the two wheels. u_yaw > 0 turns the robot counter-clockwise.

The switching law with temperature T (``params.temperature``), for the proposed mode (Case 3)::

    ζ_k    = ζ_{k−1} + β_ζ (max_i η_i − ζ_{k−1})          indicator low-pass (β_ζ = 1: none)
    η*_k   = η* + k_μ μ̂_k + k_a d_k                       threshold (k_μ = k_a = 0: the paper's)
    above  = S(ζ_k − η*_k),   hold = S(η*_k − ζ_k) − S(ρ_off η*_k − ζ_k)
    ramp   = 0.5 + C((ζ_k − η*_k) / w − 0.5, 0.5)         (w = 0: ramp = 1)
    gate_k = above · ramp + hold · gate_{k−1}
    u_vel' = gate_k · C(u_vel, |τ̂_max| + ρ dt) + (1 − gate_k) · u_vel

with ``S`` = :func:`~twipjax.smoothing.soft_step` and ``C`` = :func:`~twipjax.smoothing.soft_clip`
at temperature T (the torque clip at a width ``T · 2 τ_max``). At T = 0 this is the exact,
non-smooth law; every chattering-free variant is the same law with other
:class:`SwitchingParams`:

* **plain** (the paper): no filter, ρ_off = 1 (then ``hold`` is identically 0), w = 0:
  ``gate = H(max_i η_i − η*)``.
* **hysteresis**: the limit engages above η* and releases only below ρ_off η* (0 < ρ_off < 1);
  in between the gate keeps its last value.
* **filtered**: ζ is the indicator low-passed with time constant τ_ζ (``indicator_time_constant``).
* **blend**: the limit engages gradually, ``gate = clip((ζ − η*) / w, 0, 1)``.
* **friction-adaptive** threshold (the paper's §5 suggestion): ``μ̂`` is the friction in use,
  ``|F̂_d| / N̂`` (eq. 10 over the normal force estimated from the pitch signals,
  :func:`~twipjax.control.estimators.normal_force_estimate`) low-passed with
  ``friction_time_constant`` — a lower
  bound on μ_s while the wheels grip and ≈ μ_k while they slide — and
  ``d = |u_vel| / ((m_B + 2 m_W) r² + 2 J_W) / ω̇_max`` is the wheel acceleration the velocity loop
  demands on a gripping floor (no-slip eq. 1 at θ = 0) as a fraction of ω̇_max, so that
  ``η*_k`` grows with the acceleration the tracking task needs and with the friction the surface
  has shown it can carry.

Gain schedule (optional, ``params.schedule``): the four gains and the base η* are then read each
period from tables over the period's own chassis-speed estimate V = r ω̄ (signed, m/s) and
friction in use μ̂, by bilinear interpolation clamped to the knot range
(:mod:`twipjax.control.schedule`); a 1×1 schedule is the constant law exactly. The rest of the law
is the same code.

For ``pid`` the gate is 0 and for ``mtte`` it is 1 (applied to the *total* input); ``mode`` is a
traced integer, so the three controllers can be ``vmap``-ed.

Signal processing (per control period dt): the encoders read each wheel's angle relative to the
body, φ_rel = φ − θ, possibly wrapped; their increment Δφ_rel is unwrapped modulo
``encoder_period`` (2π by default, :func:`unwrap_increment`). The absolute wheel rate is
``ω = Δφ_rel / dt + θ̇_gyro`` (``wheel_rate_source = "gyro"``, the default), or the earlier
``ω = (Δφ_rel + Δθ) / dt`` (``"pitch_difference"``, which differentiates the attitude angle and so
amplifies its noise by 1/dt per difference); ω̇ is the backward difference of ω (for ``gyro``,
``Δ²φ_rel / dt² + Δθ̇ / dt``); θ̈ is the backward difference of the gyro; V̇ inverts eq. (7) with
the raw θ̈. ω̇, θ̈ and V̇ then pass through the same first-order low-pass filter (time constant
``filter_time_constant``; 0 = none), so that η compares V̇ and rω̇ with equal lag. The MTT uses the
*measured* motor torque of the last period in eq. (10) (the torque that produced the measured
accelerations).

Gradients through the estimators
--------------------------------
ω̇ and θ̈ are differences of differences of the measured state, so their derivative with respect
to the plant state carries 1/dt² (10⁶ at 1 kHz). Through η, the switch and eq. (12), reverse mode
then builds cotangents of order 10¹⁴ over a 6 s rollout on noisy sensors, and some overflow
float32. ``estimator_gradients = 0`` treats ω̇, θ̈ and V̇ as measured constants in reverse mode
(``stop_gradient``); the forward law is bit-identical either way. The tuning script uses 0.

Starting from rest (a choice the paper leaves open)
----------------------------------------------------
With α = 1 on a gripping surface, eq. (12) returns exactly the torque that produced the measured
accelerations, i.e. the last applied torque. Limiting the total torque to it at all times (Case 2)
would forbid the torque from ever growing: from rest the robot could never start. twipjax gives
the limit a headroom of one control period's slew, ``|τ|_limit = |τ̂_max| + ρ dt`` with
``ρ = mtt_slew_rate = 200 N·m/s`` (0.2 N·m per 1 ms period). On a gripping surface, where
τ̂_max equals the last applied torque, the conventional MTTE then acts as a slew-rate limit of ρ;
once a wheel slips, τ̂_max drops to the torque the ground transmits and the limit clamps to it.
The same headroom applies to the proposed limiter while it is engaged (one law). The outcomes of
the docs' reproduction table do not change for ρ from 50 to 2000 N·m/s (measured on the acceleration and
deceleration scenarios).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from twipjax.control import estimators as est
from twipjax.control.defaults import (  # noqa: F401  (re-exported)
    CONTROL_PERIOD,
    ENCODER_PERIOD,
    MODES,
    MTT_SLEW_RATE,
    PAPER_ALPHA,
    PAPER_ETA_THRESHOLD,
    PAPER_GAINS,
    PAPER_YAW_GAINS,
    PLAIN_SWITCHING,
    WHEEL_RATE_SOURCES,
)
from twipjax.control.interface import Controller, Reference  # noqa: F401  (re-exported)
from twipjax.control.schedule import GainSchedule, schedule_values, validate_schedule
from twipjax.dynamics.params import RobotParams, paper_robot, validate_robot
from twipjax.dynamics.sensors import Measurement
from twipjax.smoothing import soft_clip, soft_step


class SwitchingParams(NamedTuple):
    """Parameters of the proposed limiter's switch (module docstring); the defaults are the paper's
    plain switch."""

    # ρ_off in (0, 1]: release below ρ_off η* (1: no hysteresis)
    release_ratio: Any = PLAIN_SWITCHING["release_ratio"]
    # s, τ_ζ >= 0: low-pass on max_i η_i (0: none)
    indicator_time_constant: Any = PLAIN_SWITCHING["indicator_time_constant"]
    # w >= 0, η units: the limit ramps in over [η*, η* + w] (0: on-off)
    blend_width: Any = PLAIN_SWITCHING["blend_width"]
    # k_μ >= 0: η* grows by k_μ μ̂
    friction_gain: Any = PLAIN_SWITCHING["friction_gain"]
    # k_a >= 0: η* grows by k_a d
    demand_gain: Any = PLAIN_SWITCHING["demand_gain"]
    # s, > 0: low-pass of the friction-in-use estimate μ̂
    friction_time_constant: Any = PLAIN_SWITCHING["friction_time_constant"]


PLAIN_SWITCH = SwitchingParams()
"""The paper's on-off switch."""


class ControllerParams(NamedTuple):
    """Controller parameters: a pytree that optax can update (``mode`` excepted)."""

    gains: Any  # (4,) [K_Pθ N·m/rad, K_Dθ N·m·s/rad, K_Pv N·s, K_Iv N], all < 0
    yaw_gains: Any  # (2,) [K_Pψ N·m·s/rad, K_Iψ N·m/rad], >= 0
    eta_threshold: Any  # () η*, > 0
    alpha: Any  # () acceleration ratio α of eq. (12), 0 < α <= 1
    temperature: Any  # () limiter temperature T >= 0 (0: exact)
    filter_time_constant: Any  # () s, low-pass on ω̇, θ̈, V̇ (0: none)
    mtt_slew_rate: Any  # () N·m/s, headroom of the limit above |τ̂_max| per second (docstring)
    dt: Any  # () s, control period
    mode: Any  # () int, MODES[name]
    model: RobotParams  # nominal robot model used by the estimators
    switching: SwitchingParams = PLAIN_SWITCH  # the proposed limiter's switch
    wheel_rate_source: Any = WHEEL_RATE_SOURCES["gyro"]  # () int, WHEEL_RATE_SOURCES[name]
    encoder_period: Any = ENCODER_PERIOD  # () rad, encoder wrap period (0: none)
    # () 1: reverse mode differentiates through the difference estimators (ω̇, θ̈, V̇); 0: treats
    # their values as constants (stop_gradient). The forward law is the same either way.
    estimator_gradients: Any = 1.0
    # GainSchedule or None: when set, the four gains and η* are read from its tables at this
    # period's (V, μ̂) (twipjax.control.schedule) and ``gains``/``eta_threshold`` are unused
    schedule: Any = None


class ControllerState(NamedTuple):
    """Memory of the controller between periods."""

    encoder: Any  # (2,) rad, last raw encoder reading (relative to the body, possibly wrapped)
    pitch: Any  # () rad, last attitude pitch (used by ``pitch_difference`` only)
    wheel_rate: Any  # (2,) rad/s, last wheel rate
    wheel_acc: Any  # (2,) rad/s², filtered
    pitch_rate: Any  # () rad/s, last gyro pitch rate
    pitch_acc: Any  # () rad/s², filtered
    chassis_acc: Any  # () m/s², filtered V̇
    vel_integral: Any  # () m, ∫(V_ref − V) dt
    yaw_integral: Any  # () rad, ∫(ψ̇_ref − ψ̇) dt
    slip_observer: Any  # () λ̂ of eq. (5) (diagnostic baseline)
    indicator: Any  # () ζ, low-passed max_i η_i
    gate: Any  # () last limiter gate in [0, 1]
    friction_estimate: Any  # () μ̂, friction in use


class ControllerInfo(NamedTuple):
    """Per-period signals, enough to draw every figure of the paper."""

    u_pitch: Any  # () N·m
    u_vel: Any  # () N·m, after the limiter
    u_vel_command: Any  # () N·m, before the limiter
    tau: Any  # () N·m, total longitudinal torque
    tau_max: Any  # () N·m, τ̂_max of eq. (12) (signed)
    eta: Any  # (2,) slip indicator per wheel
    limiter: Any  # () gate in [0, 1] (1: limit engaged)
    v_wheel: Any  # () m/s, r ω̄
    chassis_acc: Any  # () m/s², estimated V̇
    wheel_acc: Any  # (2,) rad/s², estimated ω̇
    pitch_acc: Any  # () rad/s², estimated θ̈
    driving_force: Any  # () N, F̂_d of eq. (10)
    u_yaw: Any  # () N·m
    slip_observer: Any  # () λ̂ of eq. (5)
    threshold: Any  # () η*_k, the (possibly adaptive) switching threshold
    indicator: Any  # () ζ, the (possibly filtered) indicator the switch compares with η*_k
    friction_estimate: Any  # () μ̂


def paper_controller(mode: str = "proposed", model: RobotParams | None = None, **overrides):
    """The paper's simulation controller (§4): gains [−120, −15, −15, −1.2], η* = 0.1, α = 1."""
    if mode not in MODES:
        raise ValueError(f"unknown controller mode {mode!r}; expected one of {sorted(MODES)}")
    params = ControllerParams(
        gains=np.array(PAPER_GAINS),
        yaw_gains=np.array(PAPER_YAW_GAINS),
        eta_threshold=PAPER_ETA_THRESHOLD,
        alpha=PAPER_ALPHA,
        temperature=0.0,
        filter_time_constant=0.0,
        mtt_slew_rate=MTT_SLEW_RATE,
        dt=CONTROL_PERIOD,
        mode=MODES[mode],
        model=paper_robot() if model is None else model,
    )._replace(**overrides)
    return validate_controller(params)


def validate_controller(params: ControllerParams) -> ControllerParams:
    """Check concrete parameters before any jit; raise ``ValueError`` naming the field."""

    def vector(name, n):
        raw = getattr(params, name)
        try:
            a = np.asarray(raw, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"controller field {name!r}: expected {n} numbers, got {raw!r}") from None
        if a.shape != (n,):
            raise ValueError(f"controller field {name!r}: expected shape ({n},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"controller field {name!r}: must be finite, got {a.tolist()}")
        return a

    def scalar(name):
        raw = getattr(params, name)
        try:
            a = np.asarray(raw, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"controller field {name!r}: expected a number, got {raw!r}") from None
        if a.shape != () or not math.isfinite(float(a)):
            raise ValueError(f"controller field {name!r}: expected a finite scalar, got {raw!r}")
        return float(a)

    gains = vector("gains", 4)
    if np.any(gains >= 0):
        raise ValueError(f"controller field 'gains': all four must be negative (§2.2), got {gains.tolist()}")
    yaw = vector("yaw_gains", 2)
    if np.any(yaw < 0):
        raise ValueError(f"controller field 'yaw_gains': must be >= 0, got {yaw.tolist()}")
    eta = scalar("eta_threshold")
    if eta <= 0:
        raise ValueError(f"controller field 'eta_threshold': η* must be > 0, got {eta}")
    alpha = scalar("alpha")
    if not 0 < alpha <= 1:
        raise ValueError(f"controller field 'alpha': need 0 < α <= 1, got {alpha}")
    temperature = scalar("temperature")
    if temperature < 0:
        raise ValueError(f"controller field 'temperature': must be >= 0, got {temperature}")
    tau_f = scalar("filter_time_constant")
    if tau_f < 0:
        raise ValueError(f"controller field 'filter_time_constant': must be >= 0, got {tau_f}")
    slew = scalar("mtt_slew_rate")
    if slew < 0:
        raise ValueError(f"controller field 'mtt_slew_rate': must be >= 0, got {slew}")
    dt = scalar("dt")
    if dt <= 0:
        raise ValueError(f"controller field 'dt': must be > 0, got {dt}")
    switching = validate_switching(params.switching)
    mode = params.mode
    if isinstance(mode, str):
        if mode not in MODES:
            raise ValueError(
                f"controller field 'mode': unknown mode {mode!r}; expected one of {sorted(MODES)}")
        mode = MODES[mode]
    if int(mode) not in MODES.values() or float(mode) != int(mode):
        raise ValueError(f"controller field 'mode': expected one of {MODES}, got {mode!r}")
    source = params.wheel_rate_source
    if isinstance(source, str):
        if source not in WHEEL_RATE_SOURCES:
            raise ValueError(f"controller field 'wheel_rate_source': unknown source {source!r}; "
                             f"expected one of {sorted(WHEEL_RATE_SOURCES)}")
        source = WHEEL_RATE_SOURCES[source]
    try:
        source = float(np.asarray(source, dtype=float))
    except (TypeError, ValueError):
        source = math.nan
    if source not in WHEEL_RATE_SOURCES.values():
        raise ValueError(f"controller field 'wheel_rate_source': expected one of "
                         f"{WHEEL_RATE_SOURCES}, got {params.wheel_rate_source!r}")
    period = scalar("encoder_period")
    if period < 0:
        raise ValueError(f"controller field 'encoder_period': must be >= 0 rad, got {period}")
    keep = scalar("estimator_gradients")
    if keep not in (0.0, 1.0):
        raise ValueError(f"controller field 'estimator_gradients': 0 or 1, got {keep}")
    schedule = None if params.schedule is None else validate_schedule(params.schedule)
    return ControllerParams(
        gains=gains, yaw_gains=yaw, eta_threshold=eta, alpha=alpha, temperature=temperature,
        filter_time_constant=tau_f, mtt_slew_rate=slew, dt=dt, mode=int(mode),
        model=validate_robot(params.model), switching=switching, wheel_rate_source=int(source),
        encoder_period=period, estimator_gradients=keep, schedule=schedule,
    )


def validate_switching(switching: SwitchingParams) -> SwitchingParams:
    """Check concrete :class:`SwitchingParams`; raise ``ValueError`` naming the field."""
    if not isinstance(switching, SwitchingParams):
        raise ValueError(f"controller field 'switching': expected SwitchingParams, got "
                         f"{type(switching).__name__}")
    values = {}
    for name in SwitchingParams._fields:
        raw = getattr(switching, name)
        try:
            a = np.asarray(raw, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"switching field {name!r}: expected a number, got {raw!r}") from None
        if a.shape != () or not math.isfinite(float(a)):
            raise ValueError(f"switching field {name!r}: expected a finite scalar, got {raw!r}")
        values[name] = float(a)
    if not 0 < values["release_ratio"] <= 1:
        raise ValueError(f"switching field 'release_ratio': need 0 < ρ_off <= 1, got "
                         f"{values['release_ratio']}")
    for name in ("indicator_time_constant", "blend_width", "friction_gain", "demand_gain"):
        if values[name] < 0:
            raise ValueError(f"switching field {name!r}: must be >= 0, got {values[name]}")
    if values["friction_time_constant"] <= 0:
        raise ValueError("switching field 'friction_time_constant': must be > 0, got "
                         f"{values['friction_time_constant']}")
    return SwitchingParams(**values)


def params_from_frozen(config, model: RobotParams | None = None) -> ControllerParams:
    """``ControllerParams`` at T = 0 from a :class:`twipjax.control.frozen.FrozenConfig`.

    ``model`` supplies the robot fields a frozen file does not hold (I_1, I_3, track, ...); the
    frozen estimator constants and torque limit override it. A v4 gain schedule becomes
    ``schedule``; ``gains`` and ``eta_threshold`` (unused then) hold its first knot's values.
    A file with a ``residual`` section is another law: a ``ValueError`` points to
    :func:`twipjax.control.frozen.controller_from_config`.
    """
    if getattr(config, "residual", None) is not None:
        raise ValueError("params_from_frozen: this frozen file holds a residual MLP, which "
                         "ControllerParams cannot carry; load it with twipjax.control.frozen."
                         "controller_from_config (or residual.residual_from_frozen)")
    base = paper_robot() if model is None else model
    rob = base._replace(**config.robot, torque_max=config.torque_limit)
    schedule, gains, eta = None, config.gains, config.eta_threshold
    if config.schedule is not None:
        t = config.schedule
        schedule = GainSchedule(
            speed_knots=np.array(t["speed_knots_m_s"]), friction_knots=np.array(t["friction_knots"]),
            gains=np.stack([np.array(t[k]) for k in ("K_P_theta", "K_D_theta", "K_P_v", "K_I_v")],
                           axis=-1),
            eta_threshold=np.array(t["eta_threshold"]))
        gains, eta = schedule.gains[0, 0], schedule.eta_threshold[0, 0]
    return validate_controller(ControllerParams(
        gains=np.array(gains), yaw_gains=np.array(config.yaw_gains),
        eta_threshold=eta, alpha=config.alpha, temperature=0.0,
        filter_time_constant=config.filter_time_constant, mtt_slew_rate=config.mtt_slew_rate,
        dt=config.dt, mode=MODES[config.mode], model=rob,
        switching=SwitchingParams(**config.switching),
        wheel_rate_source=WHEEL_RATE_SOURCES[config.wheel_rate_source],
        encoder_period=config.encoder_period, schedule=schedule,
    ))


def init_state(measurement: Measurement, params: ControllerParams, wheel_rate=(0.0, 0.0)):
    """Controller memory before the first period; ``wheel_rate`` (rad/s) is the known initial ω.

    The remembered encoder and pitch are set one period back along the measured rates, so the
    first period reconstructs ω = ``wheel_rate`` with either ``wheel_rate_source``.
    """
    wheel_rate = jnp.asarray(wheel_rate, dtype=jnp.result_type(float)) + jnp.zeros(2)
    zero = jnp.zeros(())
    return ControllerState(
        encoder=measurement.encoder - params.dt * (wheel_rate - measurement.pitch_rate),
        pitch=measurement.pitch - params.dt * measurement.pitch_rate,
        wheel_rate=wheel_rate,
        wheel_acc=jnp.zeros(2),
        pitch_rate=measurement.pitch_rate,
        pitch_acc=zero,
        chassis_acc=zero,
        vel_integral=zero,
        yaw_integral=zero,
        slip_observer=zero,
        indicator=zero,
        gate=zero,
        friction_estimate=zero,
    )


def unwrap_increment(delta, period):
    """``delta − P·floor(delta / P + 1/2)``: an encoder increment unwrapped into [−P/2, P/2).

    ``period`` P (rad) 0 leaves ``delta`` as it is. The gradient is 1 (floor is piecewise constant).
    """
    safe = jnp.where(period > 0, period, 1.0)
    return jnp.where(period > 0, delta - safe * jnp.floor(delta / safe + 0.5), delta)


def wheel_rate_estimate(encoder, pitch, pitch_rate, state: ControllerState, params: ControllerParams):
    """(2,) absolute wheel rate ω (rad/s) from the relative encoders (module docstring).

    ``gyro``: ``Δφ_rel / dt + θ̇_gyro``; ``pitch_difference``: ``(Δφ_rel + Δθ) / dt``. ``Δφ_rel`` is
    unwrapped modulo ``params.encoder_period``.
    """
    d_enc = unwrap_increment(encoder - state.encoder, params.encoder_period)
    from_gyro = d_enc / params.dt + pitch_rate
    from_pitch = (d_enc + (pitch - state.pitch)) / params.dt
    return jnp.where(jnp.asarray(params.wheel_rate_source) == WHEEL_RATE_SOURCES["gyro"],
                     from_gyro, from_pitch)


def switching_threshold(friction_estimate, demand, params: ControllerParams, eta_threshold=None):
    """η*_k = η* + k_μ μ̂ + k_a d (module docstring); the paper's constant η* by default.

    ``eta_threshold``: () the base η* (the gain schedule's value); ``None``: ``params``'."""
    sw = params.switching
    base = params.eta_threshold if eta_threshold is None else eta_threshold
    return base + sw.friction_gain * friction_estimate + sw.demand_gain * demand


def gains_in_use(params: ControllerParams, speed, friction):
    """``(gains (4,), η* ())`` of this period: the constants, or the schedule's at V = ``speed``
    m/s and μ̂ = ``friction`` (bilinear, clamped; :mod:`twipjax.control.schedule`)."""
    if params.schedule is None:  # a static choice: the constant law
        return params.gains, params.eta_threshold
    return schedule_values(params.schedule, speed, friction)


def limiter_gate(indicator, threshold, gate_prev, switching: SwitchingParams, temperature):
    """The proposed limiter's gate in [0, 1] (module docstring), exact at ``temperature`` 0.

    ``indicator``: () ζ; ``threshold``: () η*_k > 0; ``gate_prev``: () the last gate. The plain
    switch (``PLAIN_SWITCH``) gives ``soft_step(ζ − η*, T)`` and ignores ``gate_prev``.
    """
    x = indicator - threshold
    above = soft_step(x, temperature)
    hold = (soft_step(threshold - indicator, temperature)
            - soft_step(switching.release_ratio * threshold - indicator, temperature))
    width = switching.blend_width
    safe = jnp.where(width > 0, width, 1.0)
    ramp = jnp.where(width > 0, 0.5 + soft_clip(x / safe - 0.5, 0.5, temperature), 1.0)
    return above * ramp + hold * gate_prev


def switching_limiter(u_pitch, u_vel, switch, tau_max, params: ControllerParams):
    """The MTT limiter of the three modes at temperature ``params.temperature`` (Fig. 5, 6).

    ``u_pitch``, ``u_vel``: () N·m commands; ``switch``: () the proposed mode's gate in [0, 1]
    (:func:`limiter_gate`); ``tau_max``: () N·m, eq. (12). Returns ``(tau, u_vel_limited, gate)``:
    the total torque, the velocity input after the limiter (for ``mtte``: ``tau − u_pitch``) and
    the gate in [0, 1] that was applied (0 for ``pid``, 1 for ``mtte``).
    """
    mode = jnp.asarray(params.mode)
    is_mtte = mode == MODES["mtte"]
    gate = jnp.where(mode == MODES["pid"], 0.0, jnp.where(is_mtte, 1.0, switch))
    limited_input = jnp.where(is_mtte, u_pitch + u_vel, u_vel)
    torque_width = params.temperature * 2.0 * params.model.torque_max
    bound = jnp.abs(tau_max) + params.mtt_slew_rate * params.dt
    clipped = soft_clip(limited_input, bound, torque_width)
    limited = gate * clipped + (1.0 - gate) * limited_input
    tau = jnp.where(is_mtte, limited, u_pitch + limited)
    return tau, tau - u_pitch, gate


def controller_step(state: ControllerState, measurement: Measurement, reference: Reference,
                    params: ControllerParams):
    """One control period: ``(state, measurement, reference, params) -> (torques, state, info)``.

    Returns the (2,) wheel torque commands (left, right), N·m, positive driving forward, clipped
    to the motor limit ``model.torque_max``.
    """
    model, dt = params.model, params.dt
    beta = dt / (params.filter_time_constant + dt)

    wheel_rate = wheel_rate_estimate(measurement.encoder, measurement.pitch, measurement.pitch_rate,
                                     state, params)
    wheel_acc = state.wheel_acc + beta * ((wheel_rate - state.wheel_rate) / dt - state.wheel_acc)
    pitch_acc_raw = (measurement.pitch_rate - state.pitch_rate) / dt
    pitch_acc = state.pitch_acc + beta * (pitch_acc_raw - state.pitch_acc)
    v_dot_raw = est.chassis_acceleration(
        measurement.imu_acc, measurement.pitch, measurement.pitch_rate, pitch_acc_raw, model.l_imu)
    chassis_acc = state.chassis_acc + beta * (v_dot_raw - state.chassis_acc)
    # Reverse mode only: optionally treat the twice-differenced signals as measured constants.
    # Their derivative w.r.t. the plant state carries 1/dt² (1e6 at 1 kHz); through the switch and
    # eq. (12) it makes backward cotangents explode on noisy sensors (module docstring).
    keep = params.estimator_gradients
    wheel_acc, pitch_acc, chassis_acc, pitch_acc_raw = (
        keep * x + (1.0 - keep) * jax.lax.stop_gradient(x)
        for x in (wheel_acc, pitch_acc, chassis_acc, pitch_acc_raw))
    eta = est.slip_indicator(chassis_acc, wheel_acc, model.r, model.wheel_acc_max)

    # MTT estimation, eqs. (10) and (12), from the measured torque of the last period, and the
    # friction in use μ̂ (before the gains: a gain schedule reads it).
    torque_meas = jnp.sum(measurement.motor_torque)
    force = est.driving_force(torque_meas, jnp.mean(wheel_acc), model)
    tau_max = est.max_transmissible_torque(
        force, measurement.pitch, measurement.pitch_rate, pitch_acc, params.alpha, model)
    sw = params.switching
    beta_mu = dt / (sw.friction_time_constant + dt)
    friction_estimate = state.friction_estimate + beta_mu * (
        est.friction_in_use(force, measurement.pitch, measurement.pitch_rate, pitch_acc, model)
        - state.friction_estimate)

    # Baseline (Case 1): PD on pitch, PI on velocity, PI on yaw rate; gains at (V, μ̂).
    v_wheel = model.r * jnp.mean(wheel_rate)
    gains, eta_star = gains_in_use(params, v_wheel, friction_estimate)
    e_v = reference.v_ref - v_wheel
    vel_integral = state.vel_integral + dt * e_v
    kp_th, kd_th, kp_v, ki_v = (gains[i] for i in range(4))
    u_pitch = kp_th * (0.0 - measurement.pitch) + kd_th * (0.0 - measurement.pitch_rate)
    u_vel_cmd = kp_v * e_v + ki_v * vel_integral
    e_yaw = reference.yaw_rate_ref - measurement.yaw_rate
    yaw_integral = state.yaw_integral + dt * e_yaw
    u_yaw = params.yaw_gains[0] * e_yaw + params.yaw_gains[1] * yaw_integral

    # The switch (module docstring): filtered indicator, adaptive threshold, hysteresis, blend.
    beta_ind = dt / (sw.indicator_time_constant + dt)
    max_eta = jnp.max(eta)
    indicator = jnp.where(sw.indicator_time_constant > 0,  # exactly max η without a filter
                          state.indicator + beta_ind * (max_eta - state.indicator), max_eta)
    demand = est.demanded_wheel_acceleration(u_vel_cmd, model)
    threshold = switching_threshold(friction_estimate, demand, params, eta_star)
    switch = limiter_gate(indicator, threshold, state.gate, sw, params.temperature)
    tau, u_vel, gate = switching_limiter(u_pitch, u_vel_cmd, switch, tau_max, params)
    torques = jnp.clip(jnp.stack([0.5 * (tau - u_yaw), 0.5 * (tau + u_yaw)]),
                       -model.torque_max, model.torque_max)

    slip_observer = state.slip_observer + dt * est.slip_ratio_observer_rate(
        state.slip_observer, jnp.mean(wheel_rate), jnp.mean(wheel_acc), torque_meas,
        model.m_body + 2.0 * model.m_wheel, 2.0 * model.J_wheel, model.r)
    new_state = ControllerState(
        encoder=measurement.encoder, pitch=measurement.pitch, wheel_rate=wheel_rate, wheel_acc=wheel_acc,
        pitch_rate=measurement.pitch_rate, pitch_acc=pitch_acc, chassis_acc=chassis_acc,
        vel_integral=vel_integral, yaw_integral=yaw_integral, slip_observer=slip_observer,
        indicator=indicator, gate=gate, friction_estimate=friction_estimate,
    )
    info = ControllerInfo(
        u_pitch=u_pitch, u_vel=u_vel, u_vel_command=u_vel_cmd, tau=tau, tau_max=tau_max, eta=eta,
        limiter=gate, v_wheel=v_wheel, chassis_acc=chassis_acc, wheel_acc=wheel_acc,
        pitch_acc=pitch_acc, driving_force=force, u_yaw=u_yaw, slip_observer=slip_observer,
        threshold=threshold, indicator=indicator, friction_estimate=friction_estimate,
    )
    return torques, new_state, info


def paper_init(measurement: Measurement, params: ControllerParams, wheel_rate=(0.0, 0.0)):
    """The :class:`~twipjax.control.interface.Controller` ``init`` of the paper's law
    (:func:`init_state`)."""
    return init_state(measurement, params, wheel_rate)


def paper_step(state: ControllerState, measurement: Measurement, reference: Reference,
               params: ControllerParams, temperature):
    """The :class:`~twipjax.control.interface.Controller` ``step`` of the paper's law:
    :func:`controller_step` at limiter temperature ``temperature`` (it replaces
    ``params.temperature``), returning ``(state, torques, info)``."""
    torques, state, info = controller_step(state, measurement, reference,
                                           params._replace(temperature=temperature))
    return state, torques, info


def paper_period(params: ControllerParams):
    """The paper law's control period, ``params.dt`` (s)."""
    return params.dt


def paper_law(params: ControllerParams | None = None, name: str | None = None, *,
              validate: bool = True) -> Controller:
    """The paper's law (any mode and variant) as a :class:`~twipjax.control.interface.Controller`
    with ``params`` (default: the proposed controller, :func:`paper_controller`).

    Concrete ``params`` are validated (:func:`validate_controller`) and may be stacked along a
    leading axis (several modes or variants of the law, one ``vmap``); their control periods must
    agree. ``params`` traced inside a transformation are taken as they are, with their own
    ``dt``."""
    params = paper_controller("proposed") if params is None else params
    if not isinstance(params, ControllerParams):
        raise ValueError(f"paper_law: expected ControllerParams, got {type(params).__name__}")
    if isinstance(params.dt, jax.core.Tracer):
        dt = params.dt
    else:
        dts = np.unique(np.asarray(params.dt, dtype=float).reshape(-1))
        if dts.size != 1:
            raise ValueError(f"paper_law: the stacked parameter sets have different control "
                             f"periods {dts.tolist()}")
        dt = float(dts[0])
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(params))
        if validate and not traced and np.ndim(params.dt) == 0:
            params = validate_controller(params)
    if name is None:
        mode = np.asarray(params.mode) if not isinstance(params.mode, jax.core.Tracer) else None
        names = {v: k for k, v in MODES.items()}
        name = names.get(int(mode), "paper") if mode is not None and mode.ndim == 0 else "paper"
    return Controller(init=paper_init, step=paper_step, params=params, dt=dt, name=name,
                      validate=validate_controller, period=paper_period)


def as_controller(controller, temperature=None):
    """``(Controller, temperature)`` for a study's ``controller`` argument.

    A :class:`~twipjax.control.interface.Controller` is returned as it is, at ``temperature``
    (default 0, the exact law). A bare :class:`ControllerParams` is shorthand for the paper's law
    with those parameters at their own ``params.temperature`` (unless ``temperature`` is given),
    exactly as :func:`controller_step` runs them (and not validated again)."""
    if isinstance(controller, Controller):
        return controller, 0.0 if temperature is None else temperature
    if isinstance(controller, ControllerParams):
        law = paper_law(controller, validate=False)
        return law, law.params.temperature if temperature is None else temperature
    raise ValueError(f"expected a Controller or ControllerParams, got {type(controller).__name__}")
