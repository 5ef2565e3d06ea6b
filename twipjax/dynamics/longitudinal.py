"""Longitudinal (planar) TWIP model with wheel slip: eq. (1) of the paper plus a friction force.

Notation (per example; every leaf is a scalar)
-----------------------------------------------
* ``x`` (m): axle position along the track; ``v = ẋ`` (m/s), the chassis velocity V.
* ``pitch`` θ (rad): pendulum angle from the vertical, **forward lean positive** (as in eq. 1).
* ``wheel_angle`` φ (rad): absolute rotation of the wheels (both wheels move together in this
  model), positive when rolling forward; ``wheel_rate`` ω = φ̇ (rad/s).
* ``torque`` τ (N·m): the *sum* of the two wheel torques, positive driving forward. The motors act
  between pendulum and wheels: ``+τ`` on the wheels, ``-τ`` on the pendulum.
* ``F`` (N): the total friction force of the ground on both wheels, positive forward.
* ``N`` (N): the total normal force, from the dynamics (not a constant m g).

Equations of motion (m_t = m_B + 2 m_W, I_p = I_2 + m_B l², b = m_B l)::

    m_t ẍ + b cosθ θ̈ − b sinθ θ̇²        =  F
    b cosθ ẍ + I_p θ̈ − b g sinθ          = −τ
    2 J_W φ̈                               =  τ − r F
    N = m_t g − b (sinθ θ̈ + cosθ θ̇²)

Where the wheel rolls without slipping (ẍ = r φ̈), eliminating F gives eq. (1) exactly:
``(m_t + 2J_W/r²) ẍ + b cosθ θ̈ − b sinθ θ̇² = τ/r``.

Time stepping is semi-implicit Euler at the velocity level. Friction is an *impulse* ``P = F dt``
from :func:`twipjax.dynamics.friction.friction_impulse`: the impulse that makes the slip velocity
``s = v − r ω`` zero at the end of the step, projected onto the stick/slip cone. The normal impulse
depends on θ̈ and so on ``P``; the coupling is resolved with a few fixed-point sweeps (exact at
θ = 0, and contracting by a factor ~``b sinθ``-small elsewhere). The two wheels share one
friction value each step: the average of the patches under the left and right contact points
(use the full model for surfaces that differ between the wheels). The wheels never leave the
ground in this model (``N`` is clamped at 0).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from twipjax.dynamics.friction import EXACT_CONTACT, ContactSmoothing, friction_impulse
from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.sensors import PlantKinematics, imu_acceleration
from twipjax.dynamics.surface import Surface, friction_at

NORMAL_SWEEPS = 6
"""Fixed-point sweeps that resolve the normal-force / friction coupling in one step."""


class LongitudinalState(NamedTuple):
    """Plant state; every field is a scalar (see module docstring for units and signs)."""

    x: Any  # () m, axle position
    pitch: Any  # () rad, forward lean positive
    wheel_angle: Any  # () rad, absolute wheel rotation
    v: Any  # () m/s, axle (chassis) velocity V
    pitch_rate: Any  # () rad/s
    wheel_rate: Any  # () rad/s, ω


class ContactInfo(NamedTuple):
    """Forces of the last (sub)step, for diagnostics."""

    normal_force: Any  # () N, total
    friction_force: Any  # () N, total, positive forward
    mu_s: Any  # () static coefficient under the robot
    mu_k: Any  # () kinetic coefficient under the robot


def rolling_state(params: RobotParams, x=0.0, pitch=0.0, v=0.0, pitch_rate=0.0):
    """A state rolling without slip at chassis speed ``v`` (``wheel_rate = v / r``)."""
    z = jnp.zeros(())
    return LongitudinalState(z + x, z + pitch, z, z + v, z + pitch_rate, z + v / params.r)


def _mass_terms(state, params):
    m_t = params.m_body + 2.0 * params.m_wheel
    i_p = params.I_pitch + params.m_body * params.l**2
    b = params.m_body * params.l
    s, c = jnp.sin(state.pitch), jnp.cos(state.pitch)
    det = m_t * i_p - (b * c) ** 2
    return m_t, i_p, b, s, c, det


def accelerations(state: LongitudinalState, torque, friction_force, params: RobotParams):
    """``(ẍ, θ̈, φ̈)`` for a given total torque and friction force (continuous time)."""
    m_t, i_p, b, s, c, det = _mass_terms(state, params)
    f_x = b * s * state.pitch_rate**2 + friction_force
    f_th = b * params.g * s - torque
    acc_x = (i_p * f_x - b * c * f_th) / det
    acc_th = (m_t * f_th - b * c * f_x) / det
    acc_phi = (torque - params.r * friction_force) / (2.0 * params.J_wheel)
    return acc_x, acc_th, acc_phi


def no_slip_accelerations(state: LongitudinalState, torque, params: RobotParams):
    """``(ẍ, θ̈)`` of eq. (1), the no-slip model (solved directly from the paper's equation)."""
    m_e = params.m_body + 2 * params.m_wheel + 2 * params.J_wheel / params.r**2
    i_p = params.I_pitch + params.m_body * params.l**2
    b = params.m_body * params.l
    s, c = jnp.sin(state.pitch), jnp.cos(state.pitch)
    rhs1 = torque / params.r + b * s * state.pitch_rate**2
    rhs2 = -torque + b * params.g * s
    det = m_e * i_p - (b * c) ** 2
    return (i_p * rhs1 - b * c * rhs2) / det, (m_e * rhs2 - b * c * rhs1) / det


def energy(state: LongitudinalState, params: RobotParams):
    """Kinetic plus potential energy (J), zero upright at rest."""
    m_t, i_p, b, s, c, _ = _mass_terms(state, params)
    kin = (
        0.5 * m_t * state.v**2
        + b * c * state.v * state.pitch_rate
        + 0.5 * i_p * state.pitch_rate**2
        + params.J_wheel * state.wheel_rate**2
    )
    return kin + b * params.g * (c - 1.0)


def step_with_contact(
    state: LongitudinalState,
    wheel_torques,
    params: RobotParams,
    surface: Surface,
    smoothing: ContactSmoothing = EXACT_CONTACT,
    *,
    dt: float = 1e-3,
):
    """One semi-implicit step of length ``dt``; returns ``(state, ContactInfo)``.

    ``wheel_torques``: (2,) N·m (left, right); each is saturated at ``±params.torque_max`` and the
    sum drives this model.
    """
    tau = jnp.sum(jnp.clip(wheel_torques, -params.torque_max, params.torque_max))
    m_t, i_p, b, s, c, det = _mass_terms(state, params)
    half = 0.5 * params.track
    mu_sl, mu_kl = friction_at(surface, state.x, half, smoothing.terrain)
    mu_sr, mu_kr = friction_at(surface, state.x, -half, smoothing.terrain)
    mu_s, mu_k = 0.5 * (mu_sl + mu_sr), 0.5 * (mu_kl + mu_kr)

    ax, ath, aphi = accelerations(state, tau, 0.0, params)
    v_free = state.v + dt * ax
    th_free = state.pitch_rate + dt * ath
    w_free = state.wheel_rate + dt * aphi
    # Response of (v, θ̇, ω) to a unit forward friction impulse, and the slip's response.
    dv, dth, dw = i_p / det, -b * c / det, -params.r / (2.0 * params.J_wheel)
    slip_free = v_free - params.r * w_free
    p_req = -slip_free / (dv - params.r * dw)
    scale = m_t * params.g * dt

    def normal_impulse(p):
        d_pitch_rate = th_free - state.pitch_rate + dth * p
        return jnp.maximum(dt * (m_t * params.g - b * c * state.pitch_rate**2) - b * s * d_pitch_rate, 0.0)

    p = p_req  # start from the sticking hypothesis: stick wherever sticking is consistent
    for _ in range(NORMAL_SWEEPS):
        p_n = normal_impulse(p)
        p = friction_impulse(p_req[None], p_n, mu_s, mu_k, smoothing.friction, scale)[0]
    v = v_free + dv * p
    pitch_rate = th_free + dth * p
    wheel_rate = w_free + dw * p
    new = LongitudinalState(
        x=state.x + dt * v,
        pitch=state.pitch + dt * pitch_rate,
        wheel_angle=state.wheel_angle + dt * wheel_rate,
        v=v,
        pitch_rate=pitch_rate,
        wheel_rate=wheel_rate,
    )
    return new, ContactInfo(normal_impulse(p) / dt, p / dt, mu_s, mu_k)


def step(state, wheel_torques, params, surface, smoothing=EXACT_CONTACT, *, dt=1e-3):
    """One step of :func:`step_with_contact`, returning only the new state."""
    return step_with_contact(state, wheel_torques, params, surface, smoothing, dt=dt)[0]


def kinematics(prev: LongitudinalState, new: LongitudinalState, wheel_torques, normal_force,
               params: RobotParams, dt: float = 1e-3) -> PlantKinematics:
    """What the sensors see after the step ``prev -> new`` (accelerations of that step)."""
    zero = jnp.zeros_like(new.x)
    chassis_acc = (new.v - prev.v) / dt
    pitch_acc = (new.pitch_rate - prev.pitch_rate) / dt
    return PlantKinematics(
        x=new.x,
        y=zero,
        yaw=zero,
        v=new.v,
        chassis_acc=chassis_acc,
        vertical_acc=zero,
        pitch=new.pitch,
        pitch_rate=new.pitch_rate,
        pitch_acc=pitch_acc,
        yaw_rate=zero,
        wheel_angle=jnp.stack([new.wheel_angle, new.wheel_angle]),
        wheel_rate=jnp.stack([new.wheel_rate, new.wheel_rate]),
        wheel_torque=jnp.clip(wheel_torques, -params.torque_max, params.torque_max),
        airborne=normal_force <= 0.0,
        imu_acc=imu_acceleration(new.pitch, new.pitch_rate, pitch_acc, chassis_acc, zero,
                                 params.l_imu, params.g),
    )
