"""A worked user controller: LQR with integral action plus a slip-ratio traction-control layer.

This is the kind of anti-slip law a researcher brings to compare with the paper's: the balance
and velocity gains come from the Riccati solution at the nominal robot
(:func:`twipjax.dynamics.linear.lqi_design`), and a traction-control layer reduces the
velocity-tracking torque when the estimated slip ratio of eq. (4) grows. It implements the
:class:`~twipjax.control.interface.Controller` contract, so every study runs it.

Signs and units (SI; the conventions of :mod:`twipjax.control.interface`)::

    ω_i    = unwrap(Δφ_rel,i) / dt + θ̇_gyro                 rad/s  (the paper law's "gyro" source)
    V_w    = r (ω_L + ω_R) / 2                                m/s    wheel speed
    V̄_w,k  = V̄_w,k−1 + dt / (τ_w + dt) (V_w − V̄_w,k−1)        m/s    its low-pass (slip estimate)
    V̇_imu  = eq. (7) inverted with θ̈ = Δθ̇_gyro / dt          m/s²
    V̂_k    = V̂_{k−1} + dt V̇_imu + (dt / τ_V) (V̄_w − V̂_{k−1})  m/s    complementary filter
    λ̂      = |V̂ − V̄_w| / max(|V̂|, |V̄_w|, v₀)                        slip ratio, eq. (4)
    g      = 1 − S((λ̂ − λ*) / w)                                      traction gate in [0, 1]
    τ_bal  = −k_θ θ − k_θ̇ θ̇,   τ_vel = −k_e (V_w − V_ref) − k_ξ ξ        N·m
    ξ_k    = ξ_{k−1} + dt g (V_w − V_ref)                     m      (the integral pauses with g)
    τ      = τ_bal + g τ_vel,   τ_L,R = τ/2 ∓ u_yaw/2,   u_yaw = K_Pψ e_ψ̇ + K_Iψ ∫e_ψ̇

``S`` is :func:`~twipjax.smoothing.soft_clip` ramp ``clip(x, 0, 1)`` at the interface's
temperature (0: the exact ramp). ``K = [k_θ, k_e, k_θ̇, k_ξ]`` is the LQR gain for
``z = [θ, V − V_ref, θ̇, ∫(V − V_ref)]``, ``τ = −K z``. The default design weighs
``Q = diag(100, 2.25, 1, 0.0144)``, ``R = 0.01``: the paper's closed-loop bandwidth, gains
[−128.6, −16.8, −16.7, −1.2] at the nominal robot (the paper's own: −120, −15, −15, −1.2).

The balance torque is never reduced (only the velocity part is), so the layer does not trade
balance for traction; its slip estimate needs V̂, which the IMU's integrated acceleration gives
only for as long as the complementary filter trusts it (``τ_V``).

Sensing. One count of a 4096-count encoder differenced over one 1 ms period is 1.5 rad/s of
wheel rate (0.14 m/s of V_w), so the raw V_w of a robot at rest jitters by a few cm/s. Eq. (4)
divides by the larger speed, which is that jitter at rest: with a floor of 1 mm/s the estimated
slip ratio of a standing robot is ≈ 1, the gate stays shut and the robot never drives (measured:
−0.2 m in the paper's 8 s acceleration scenario under ``realistic_sensors()``, against 10.9 m
with ideal sensors). The slip estimate therefore reads a low-passed wheel speed V̄_w
(``wheel_speed_time_constant`` τ_w = 20 ms) and floors the slip ratio's denominator at
``slip_speed_floor`` v₀ = 0.5 m/s, below which a slip *ratio* means nothing: there λ̂ is the slip
velocity over v₀, so a wheel spinning 50 mm/s ahead of a standing chassis reads λ̂ = 0.1 = λ*.
The velocity loop keeps the raw V_w (a 20 ms lag there is a different LQR: measured, it alone
carries the ideal-sensor acceleration ice without the traction layer).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from twipjax.control.controller import unwrap_increment
from twipjax.control.defaults import CONTROL_PERIOD, ENCODER_PERIOD, PAPER_YAW_GAINS
from twipjax.control.estimators import chassis_acceleration
from twipjax.control.interface import Controller, Reference
from twipjax.dynamics.linear import lqi_design
from twipjax.dynamics.params import RobotParams, paper_robot
from twipjax.dynamics.sensors import Measurement
from twipjax.smoothing import soft_clip

DEFAULT_Q = (100.0, 2.25, 1.0, 0.0144)
"""The default LQR state weights on ``[θ, V − V_ref, θ̇, ∫(V − V_ref)]``."""
DEFAULT_R = 0.01
"""The default LQR input weight on τ (1/(N·m)²)."""


class LQRParams(NamedTuple):
    """Parameters of the LQR + traction-control law (module docstring)."""

    gains: Any  # (4,) K for [θ, V − V_ref, θ̇, ∫(V − V_ref)], τ = −K z
    yaw_gains: Any  # (2,) [K_Pψ N·m·s/rad, K_Iψ N·m/rad], >= 0
    slip_threshold: Any  # () λ*, the slip ratio where the reduction starts (> 0)
    slip_width: Any  # () w, the reduction is complete at λ* + w (> 0)
    velocity_time_constant: Any  # () s, τ_V of the V̂ complementary filter (> 0)
    wheel_radius: Any  # () m, r
    imu_offset: Any  # () m, l_imu of eq. (7)
    torque_max: Any  # () N·m, per-motor limit (the commands are clipped to it)
    dt: Any  # () s, control period
    encoder_period: Any = ENCODER_PERIOD  # () rad, encoder wrap period (0: none)
    wheel_speed_time_constant: Any = 0.02  # () s, τ_w of the slip estimate's V_w low-pass (0: none)
    slip_speed_floor: Any = 0.5  # () m/s, v₀, the slip ratio's smallest denominator (> 0)


class LQRState(NamedTuple):
    """Memory of the LQR law between periods."""

    encoder: Any  # (2,) rad, last relative encoder reading
    pitch_rate: Any  # () rad/s, last gyro pitch rate
    wheel_speed: Any  # () m/s, V̄_w, V_w low-passed
    velocity: Any  # () m/s, V̂
    vel_integral: Any  # () m, ξ
    yaw_integral: Any  # () rad


class LQRInfo(NamedTuple):
    """Per-period signals of the LQR law."""

    tau: Any  # () N·m, total longitudinal torque before the motor clip
    tau_balance: Any  # () N·m
    tau_velocity: Any  # () N·m, before the traction gate
    traction_gate: Any  # () g in [0, 1] (1: no reduction)
    slip_ratio: Any  # () λ̂
    velocity: Any  # () m/s, V̂
    v_wheel: Any  # () m/s, V_w
    wheel_speed: Any  # () m/s, V̄_w (the slip estimate's)


def lqr_params(robot: RobotParams | None = None, q=DEFAULT_Q, r: float = DEFAULT_R,
               **overrides) -> LQRParams:
    """The default law designed at ``robot`` (default: the paper's) with weights ``q``, ``r``."""
    robot = paper_robot() if robot is None else robot
    design = lqi_design(robot, q, r)
    params = LQRParams(
        gains=np.asarray(design.gains), yaw_gains=np.array(PAPER_YAW_GAINS),
        slip_threshold=0.1, slip_width=0.2, velocity_time_constant=0.5,
        wheel_radius=float(robot.r), imu_offset=float(robot.l_imu),
        torque_max=float(robot.torque_max), dt=CONTROL_PERIOD)._replace(**overrides)
    return validate_lqr(params)


def validate_lqr(params: LQRParams) -> LQRParams:
    """Check concrete :class:`LQRParams` before any jit; ``ValueError`` names the field."""
    if not isinstance(params, LQRParams):
        raise ValueError(f"expected LQRParams, got {type(params).__name__}")
    values = {}
    for name in LQRParams._fields:
        a = np.asarray(getattr(params, name), dtype=float)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"LQR field {name!r}: must be finite, got {a.tolist()}")
        values[name] = a if a.ndim else float(a)
    if np.shape(values["gains"]) != (4,):
        raise ValueError(f"LQR field 'gains': expected shape (4,), got {np.shape(values['gains'])}")
    if np.shape(values["yaw_gains"]) != (2,) or np.any(values["yaw_gains"] < 0):
        raise ValueError(f"LQR field 'yaw_gains': expected 2 numbers >= 0, got "
                         f"{np.asarray(values['yaw_gains']).tolist()}")
    for name in ("slip_threshold", "slip_width", "velocity_time_constant", "wheel_radius",
                 "torque_max", "dt", "slip_speed_floor"):
        if np.ndim(values[name]) != 0 or values[name] <= 0:
            raise ValueError(f"LQR field {name!r}: must be a scalar > 0, got {values[name]}")
    for name in ("encoder_period", "wheel_speed_time_constant"):
        if np.ndim(values[name]) != 0 or values[name] < 0:
            raise ValueError(f"LQR field {name!r}: must be a scalar >= 0, got {values[name]}")
    return LQRParams(**values)


def lqr_init(measurement: Measurement, params: LQRParams, wheel_rate=(0.0, 0.0)) -> LQRState:
    """The memory before the first period; ``wheel_rate`` (rad/s): the wheels' known rates."""
    wheel_rate = jnp.asarray(wheel_rate, dtype=jnp.result_type(float)) + jnp.zeros(2)
    zero = jnp.zeros(())
    return LQRState(
        encoder=measurement.encoder - params.dt * (wheel_rate - measurement.pitch_rate),
        pitch_rate=measurement.pitch_rate,
        wheel_speed=params.wheel_radius * jnp.mean(wheel_rate),
        velocity=params.wheel_radius * jnp.mean(wheel_rate),
        vel_integral=zero, yaw_integral=zero)


def traction_gate(slip_ratio, params: LQRParams, temperature):
    """g = 1 − clip((λ̂ − λ*) / w, 0, 1), exact at ``temperature`` 0 (module docstring)."""
    x = (slip_ratio - params.slip_threshold) / params.slip_width
    return 0.5 - soft_clip(x - 0.5, 0.5, temperature)


def lqr_step(state: LQRState, measurement: Measurement, reference: Reference, params: LQRParams,
             temperature):
    """One period: ``(state, wheel_torques (2,) N·m, LQRInfo)`` (module docstring)."""
    dt = params.dt
    d_enc = unwrap_increment(measurement.encoder - state.encoder, params.encoder_period)
    wheel_rate = d_enc / dt + measurement.pitch_rate
    v_wheel = params.wheel_radius * jnp.mean(wheel_rate)
    wheel_speed = state.wheel_speed + dt / (params.wheel_speed_time_constant + dt) * (
        v_wheel - state.wheel_speed)
    pitch_acc = (measurement.pitch_rate - state.pitch_rate) / dt
    v_dot = chassis_acceleration(measurement.imu_acc, measurement.pitch, measurement.pitch_rate,
                                 pitch_acc, params.imu_offset)
    velocity = (state.velocity + dt * v_dot
                + dt / params.velocity_time_constant * (wheel_speed - state.velocity))
    slip_ratio = jnp.abs(velocity - wheel_speed) / jnp.maximum(
        jnp.maximum(jnp.abs(velocity), jnp.abs(wheel_speed)), params.slip_speed_floor)
    gate = traction_gate(slip_ratio, params, temperature)

    e_v = v_wheel - reference.v_ref
    vel_integral = state.vel_integral + dt * gate * e_v
    k_th, k_e, k_dth, k_xi = (params.gains[i] for i in range(4))
    tau_balance = -k_th * measurement.pitch - k_dth * measurement.pitch_rate
    tau_velocity = -k_e * e_v - k_xi * vel_integral
    tau = tau_balance + gate * tau_velocity
    e_yaw = reference.yaw_rate_ref - measurement.yaw_rate
    yaw_integral = state.yaw_integral + dt * e_yaw
    u_yaw = params.yaw_gains[0] * e_yaw + params.yaw_gains[1] * yaw_integral
    torques = jnp.clip(jnp.stack([0.5 * (tau - u_yaw), 0.5 * (tau + u_yaw)]),
                       -params.torque_max, params.torque_max)
    new_state = LQRState(encoder=measurement.encoder, pitch_rate=measurement.pitch_rate,
                         wheel_speed=wheel_speed, velocity=velocity, vel_integral=vel_integral,
                         yaw_integral=yaw_integral)
    info = LQRInfo(tau=tau, tau_balance=tau_balance, tau_velocity=tau_velocity,
                   traction_gate=gate, slip_ratio=slip_ratio, velocity=velocity, v_wheel=v_wheel,
                   wheel_speed=wheel_speed)
    return new_state, torques, info


class LQRTunable(NamedTuple):
    """The tuned coordinates: log(−K) (every gain stays negative, the sign pattern eq. (3) needs
    for stability) and log λ*, log w; the rest stays the design's."""

    log_neg_gains: Any  # (4,)
    log_slip_threshold: Any  # ()
    log_slip_width: Any  # ()


def lqr_constrain(u: LQRTunable, params: LQRParams) -> LQRParams:
    """``params`` with the gains ``K = −exp(u.log_neg_gains)`` and the traction thresholds of
    ``u`` (λ*, w = exp(·) > 0)."""
    return params._replace(gains=-jnp.exp(u.log_neg_gains), slip_threshold=jnp.exp(u.log_slip_threshold),
                           slip_width=jnp.exp(u.log_slip_width))


def lqr_unconstrain(params: LQRParams) -> LQRTunable:
    """The inverse of :func:`lqr_constrain`."""
    return LQRTunable(log_neg_gains=jnp.log(-jnp.asarray(params.gains)),
                      log_slip_threshold=jnp.log(jnp.asarray(params.slip_threshold)),
                      log_slip_width=jnp.log(jnp.asarray(params.slip_width)))


def lqr_period(params: LQRParams):
    """The control period ``params.dt`` (s)."""
    return params.dt


def lqr_controller(params: LQRParams | None = None) -> Controller:
    """The LQR + traction-control law as a :class:`~twipjax.control.interface.Controller`."""
    params = lqr_params() if params is None else validate_lqr(params)
    return Controller(init=lqr_init, step=lqr_step, params=params, dt=float(params.dt),
                      name="lqr_traction", constrain=lqr_constrain, unconstrain=lqr_unconstrain,
                      validate=validate_lqr, period=lqr_period)


LQR_TRACTION = lqr_controller()
"""The default LQR + traction law (``--controller twipjax.control.lqr:LQR_TRACTION``)."""
