"""Slip estimators of the paper's §3: each function is one equation, for one example.

Notation: V̇ chassis (axle) acceleration (m/s²), ω, ω̇ wheel rate and acceleration (rad/s, rad/s²),
θ, θ̇, θ̈ pitch and its derivatives (rad, forward lean positive), τ total wheel torque (N·m), F_d
driving force (N), α acceleration ratio (dimensionless, 0 < α <= 1).

Derivation check of eqs. (11)–(12) from (8)–(9)
------------------------------------------------
From (8) and the first line of (9): ``(m_B + 2 m_W) V̇ = F_d + m_B l (θ̇² sinθ − θ̈ cosθ)``; from the
second line of (9): ``r ω̇ = r (τ − r F_d) / (2 J_W)``. Their ratio is eq. (11) exactly, and solving
(11) for τ with ``F_d = F̂_d`` gives eq. (12) exactly: the paper's (11) and (12) agree with (8)–(9).
Two remarks: the vertical line of (8), ``F_y = −m_B g − …``, has the sign of the weight reversed
relative to its kinematic terms (it is not used by (10)–(12)); and with α = 1 on a gripping
surface, eq. (12) returns exactly the torque that produced the measured accelerations, so the MTT
is a bound on what the ground *is* transmitting, not on what it *could* transmit.
"""

from __future__ import annotations

import jax.numpy as jnp

from twipjax.dynamics.params import RobotParams


def chassis_acceleration(imu_acc, pitch, pitch_rate, pitch_acc, l_imu):
    """V̇ from the IMU by inverting eq. (7): rotate ``(a_x, a_z)`` back by θ.

    ``a_x cosθ + a_z sinθ = V̇ + l_IMU (θ̈ cosθ − θ̇² sinθ)``: gravity (and any vertical axle
    acceleration) cancels exactly, and no division by cosθ is needed.
    """
    s, c = jnp.sin(pitch), jnp.cos(pitch)
    return imu_acc[0] * c + imu_acc[1] * s - l_imu * (pitch_acc * c - pitch_rate**2 * s)


def slip_ratio(v, wheel_rate, r, eps=1e-3):
    """Eq. (4), for diagnostics (it needs the true chassis velocity V).

    ``λ = |V − rω| / max(|V|, |rω|, eps)``: magnitudes in the denominator make it defined when
    reversing, and ``eps`` (m/s) avoids 0/0 at standstill (the paper's ``max(V, rω)``).
    """
    return jnp.abs(v - r * wheel_rate) / jnp.maximum(jnp.maximum(jnp.abs(v), jnp.abs(r * wheel_rate)), eps)


def slip_ratio_observer_rate(slip, wheel_rate, wheel_acc, torque, mass, inertia, r, min_wheel_rate=1.0):
    """λ̂̇ of the slip-ratio observer, eq. (5), as a baseline.

    Eq. (5) divides by ω. A balancing TWIP's wheels pass through ω = 0 constantly, so the observer
    is frozen (rate 0) while ``|ω| < min_wheel_rate`` (rad/s); the division uses a safe denominator
    so no branch produces inf or NaN (nor NaN gradients). For the TWIP, ``mass`` is the total mass,
    ``inertia`` = 2 J_W and ``torque`` the total torque; λ is the driving slip ``(rω − V) / (rω)``.
    """
    active = jnp.abs(wheel_rate) >= min_wheel_rate
    w = jnp.where(active, wheel_rate, 1.0)
    rate = (
        -wheel_acc / w * slip
        + (1.0 + inertia / (mass * r**2)) * wheel_acc / w
        - torque / (mass * r**2 * w)
    )
    return jnp.where(active, rate, 0.0)


def slip_indicator(chassis_acc, wheel_acc, r, wheel_acc_max):
    """Acceleration slip indicator η, eq. (6): ``|V̇ − r ω̇| / (r ω̇_max)``, per wheel."""
    return jnp.abs(chassis_acc - r * wheel_acc) / (r * wheel_acc_max)


def driving_force(torque, mean_wheel_acc, params: RobotParams):
    """Driving-force estimate, eq. (10): ``F̂_d = (τ − 2 J_W ω̇_avg) / r``."""
    return (torque - 2.0 * params.J_wheel * mean_wheel_acc) / params.r


def acceleration_ratio(force, torque, pitch, pitch_rate, pitch_acc, params: RobotParams):
    """Acceleration ratio α = V̇* / (r ω̇*), eq. (11) (a diagnostic; twipjax uses α as a parameter)."""
    pendulum = params.m_body * params.l * (pitch_rate**2 * jnp.sin(pitch) - pitch_acc * jnp.cos(pitch))
    mass = params.m_body + 2.0 * params.m_wheel
    return (force + pendulum) / ((torque - params.r * force) * params.r) * (2.0 * params.J_wheel / mass)


def max_transmissible_torque(force, pitch, pitch_rate, pitch_acc, alpha, params: RobotParams):
    """Maximum transmissible torque τ̂_max, eq. (12) (total over both wheels, N·m).

    ``τ̂_max = (2J_W / (α (m_B + 2m_W) r) + r) F̂_d + 2J_W / (α (m_B + 2m_W) r) · m_B l (θ̇² sinθ − θ̈ cosθ)``.
    As α → 0 it grows without bound (no limit); α must be > 0.
    """
    k = 2.0 * params.J_wheel / (alpha * (params.m_body + 2.0 * params.m_wheel) * params.r)
    pendulum = params.m_body * params.l * (pitch_rate**2 * jnp.sin(pitch) - pitch_acc * jnp.cos(pitch))
    return (k + params.r) * force + k * pendulum


def normal_force_estimate(pitch, pitch_rate, pitch_acc, params: RobotParams):
    """N̂ = (m_B + 2 m_W) g − m_B l (sinθ θ̈ + cosθ θ̇²), N, floored at a tenth of the weight.

    The vertical balance of the longitudinal model (its module docstring) with the measured pitch
    signals; the floor keeps μ̂ bounded when the robot bounces off the ground.
    """
    weight = (params.m_body + 2.0 * params.m_wheel) * params.g
    n = weight - params.m_body * params.l * (jnp.sin(pitch) * pitch_acc
                                             + jnp.cos(pitch) * pitch_rate**2)
    return jnp.maximum(n, 0.1 * weight)


def friction_in_use(force, pitch, pitch_rate, pitch_acc, params: RobotParams):
    """``|F̂_d| / N̂``: the friction coefficient the ground is carrying (eq. 10 over
    :func:`normal_force_estimate`).

    A lower bound on μ_s while the wheels grip; ≈ μ_k while they slide (the ground then transmits
    μ_k N).
    """
    return jnp.abs(force) / normal_force_estimate(pitch, pitch_rate, pitch_acc, params)


def demanded_wheel_acceleration(u_vel, params: RobotParams):
    """``|u_vel| / (((m_B + 2 m_W) r² + 2 J_W) ω̇_max)``: the wheel acceleration the velocity
    input asks for on a gripping floor (the no-slip eq. 1 at θ = 0), as a fraction of ω̇_max."""
    m_t = params.m_body + 2.0 * params.m_wheel
    return jnp.abs(u_vel) / ((m_t * params.r**2 + 2.0 * params.J_wheel) * params.wheel_acc_max)
