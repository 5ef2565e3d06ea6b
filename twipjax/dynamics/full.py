"""Full TWIP model: planar position, yaw, pitch, vertical axle motion and two slipping wheels.

Generalised coordinates ``q`` (7,) and velocities ``qd`` (7,), in this order:

====  ===============  =======  ==============================================================
idx   name             unit     meaning
====  ===============  =======  ==============================================================
0     ``X``            m        axle centre, world forward (track) axis
1     ``Y``            m        axle centre, world left axis
2     ``z``            m        axle centre height (= r + ground height when resting)
3     ``yaw`` ψ        rad      heading, counter-clockwise seen from above
4     ``pitch`` θ      rad      pendulum angle from vertical, forward lean positive
5     ``wheel_l`` φ_L  rad      absolute rotation of the left wheel, forward rolling positive
6     ``wheel_r`` φ_R  rad      absolute rotation of the right wheel
====  ===============  =======  ==============================================================

Heading frame: ``e_f = (cosψ, sinψ, 0)`` forward, ``e_l = (−sinψ, cosψ, 0)`` left, ``e_z`` up. The
left wheel sits at ``+track/2 e_l``. The motor of wheel ``i`` applies ``+τ_i`` to the wheel and
``−τ_i`` to the pendulum (pitch); there is no roll degree of freedom (a rigid axle).

Dynamics
--------
The mass matrix and the Coriolis/gravity terms come from the Lagrangian ``T − V`` by automatic
differentiation (``M = ∂²T/∂qd²``, ``c = (∂/∂q ∂T/∂qd) qd − ∂T/∂q + ∂V/∂q``), so they are correct by
construction; a test checks them against the longitudinal model and eq. (1).

Contacts
--------
Each wheel touches the ground directly below its centre. Per step (semi-implicit Euler at the
velocity level) four contact impulses are solved with projected Gauss–Seidel (``PGS_ITERATIONS``
fixed sweeps, so the cost and the gradient graph are fixed):

* one normal impulse on the axle, ``Λ >= 0``, shared equally by the two wheels (with no roll
  degree of freedom the split is indeterminate; the symmetric split is the rigid-axle choice).
  The contact is *speculative*: ``Λ`` only acts if the gap ``z − r − h`` would close within the
  step, so free flight (rolling off the 15 cm step), landing and resting contact are one law.
  Penetration is removed at a rate ``PENETRATION_RECOVERY / dt``.
* one longitudinal friction impulse per wheel, on that wheel's own stick/slip law with the
  ``mu_s``/``mu_k`` under its contact point and normal impulse ``Λ/2``
  (:func:`twipjax.dynamics.friction.friction_impulse`);
* one lateral friction impulse on the axle, with the two wheels' mean coefficients and normal
  impulse ``Λ``. With a rigid axle the two wheels' lateral slips are the same velocity, so a
  per-wheel split would only add an indeterminate internal squeeze. Longitudinal and lateral
  friction are bounded separately (a box rather than a disc cone); lateral forces are small in
  every scenario of the paper.

The step edge is treated as a drop in the ground height under the axle; rolling over the edge's
corner is not modelled (the wheels leave the upper level when the axle passes the edge).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from twipjax.dynamics.friction import EXACT_CONTACT, ContactSmoothing, friction_impulse
from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.sensors import PlantKinematics, imu_acceleration
from twipjax.dynamics.surface import Surface, friction_at, ground_height

PGS_ITERATIONS = 12
"""Projected Gauss–Seidel sweeps over the five contact impulses in every step."""
PENETRATION_RECOVERY = 0.2
"""Fraction of a penetration removed per step."""

X, Y, Z, YAW, PITCH, WHEEL_L, WHEEL_R = range(7)


class FullState(NamedTuple):
    """Plant state of the full model."""

    q: Any  # (7,) generalised coordinates [X, Y, z, yaw, pitch, wheel_l, wheel_r]
    qd: Any  # (7,) their time derivatives (m/s, rad/s)


class FullContactInfo(NamedTuple):
    """Contact forces of the last step, for diagnostics."""

    normal_force: Any  # () N, total on both wheels
    friction_force: Any  # (2,) N, longitudinal friction on the (left, right) wheel
    lateral_force: Any  # () N, total lateral friction on the axle, positive to the left
    mu_s: Any  # (2,) static coefficients under the left and right wheel
    mu_k: Any  # (2,)


def rolling_state(params: RobotParams, x=0.0, y=0.0, yaw=0.0, pitch=0.0, v=0.0, pitch_rate=0.0,
                  yaw_rate=0.0, ground=0.0) -> FullState:
    """A state resting on ground of height ``ground`` and rolling without slip at speed ``v``."""
    half = 0.5 * params.track
    q = jnp.array([x, y, params.r + ground, yaw, pitch, 0.0, 0.0], dtype=float)
    qd = jnp.array(
        [
            v * jnp.cos(yaw),
            v * jnp.sin(yaw),
            0.0,
            yaw_rate,
            pitch_rate,
            (v - half * yaw_rate) / params.r,
            (v + half * yaw_rate) / params.r,
        ],
        dtype=float,
    )
    return FullState(q, qd)


def _frames(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero = jnp.zeros_like(c)
    e_f = jnp.stack([c, s, zero])
    e_l = jnp.stack([-s, c, zero])
    return e_f, e_l


def kinetic_energy(q, qd, params: RobotParams):
    """Kinetic energy (J) of pendulum and wheels."""
    e_f, e_l = _frames(q[YAW])
    e_z = jnp.array([0.0, 0.0, 1.0])
    st, ct = jnp.sin(q[PITCH]), jnp.cos(q[PITCH])
    pd = qd[:3]
    yaw_rate, pitch_rate = qd[YAW], qd[PITCH]
    v_com = pd + params.l * pitch_rate * (ct * e_f - st * e_z) + params.l * st * yaw_rate * e_l
    half = 0.5 * params.track
    v_left = pd - half * yaw_rate * e_f
    v_right = pd + half * yaw_rate * e_f
    body = 0.5 * params.m_body * jnp.dot(v_com, v_com) + 0.5 * (
        params.I_roll * (yaw_rate * st) ** 2
        + params.I_pitch * pitch_rate**2
        + params.I_yaw * (yaw_rate * ct) ** 2
    )
    wheels = (
        0.5 * params.m_wheel * (jnp.dot(v_left, v_left) + jnp.dot(v_right, v_right))
        + 0.5 * params.J_wheel * (qd[WHEEL_L] ** 2 + qd[WHEEL_R] ** 2)
        + params.K_wheel * yaw_rate**2
    )
    return body + wheels


def potential_energy(q, params: RobotParams):
    """Gravitational potential energy (J), zero with the axle at z = 0 and the pendulum upright."""
    m_t = params.m_body + 2.0 * params.m_wheel
    return params.g * (m_t * q[Z] + params.m_body * params.l * (jnp.cos(q[PITCH]) - 1.0))


def energy(state: FullState, params: RobotParams):
    """Total mechanical energy (J)."""
    return kinetic_energy(state.q, state.qd, params) + potential_energy(state.q, params)


def mass_matrix(q, params: RobotParams):
    """(7, 7) mass matrix ``∂²T/∂qd²``."""
    return jax.hessian(kinetic_energy, argnums=1)(q, jnp.zeros_like(q), params)


def bias_forces(q, qd, params: RobotParams):
    """(7,) Coriolis, centrifugal and gravity terms ``c(q, qd)`` (``M qdd = Q − c``)."""
    dT_dqd = lambda qq: jax.grad(kinetic_energy, argnums=1)(qq, qd, params)  # noqa: E731
    _, coriolis = jax.jvp(dT_dqd, (q,), (qd,))
    return (
        coriolis
        - jax.grad(kinetic_energy, argnums=0)(q, qd, params)
        + jax.grad(potential_energy)(q, params)
    )


def generalized_torque(wheel_torques):
    """(7,) generalised forces of the two motors, ``(τ_L, τ_R)`` N·m."""
    return jnp.zeros(7).at[PITCH].set(-jnp.sum(wheel_torques)).at[WHEEL_L].set(
        wheel_torques[0]).at[WHEEL_R].set(wheel_torques[1])


def contact_jacobian(q, params: RobotParams):
    """(4, 7) rows: axle vertical velocity, axle lateral slip, left and right longitudinal slip."""
    c, s = jnp.cos(q[YAW]), jnp.sin(q[YAW])
    half, r = 0.5 * params.track, params.r
    zero = jnp.zeros(7)
    return jnp.stack(
        [
            zero.at[Z].set(1.0),
            zero.at[X].set(-s).at[Y].set(c),
            zero.at[X].set(c).at[Y].set(s).at[YAW].set(-half).at[WHEEL_L].set(-r),
            zero.at[X].set(c).at[Y].set(s).at[YAW].set(half).at[WHEEL_R].set(-r),
        ]
    )


def wheel_contact_points(q, params: RobotParams):
    """(2, 2) world (X, Y) of the left and right contact points."""
    _, e_l = _frames(q[YAW])
    half = 0.5 * params.track
    centre = q[:2]
    return jnp.stack([centre + half * e_l[:2], centre - half * e_l[:2]])


def step_with_contact(
    state: FullState,
    wheel_torques,
    params: RobotParams,
    surface: Surface,
    smoothing: ContactSmoothing = EXACT_CONTACT,
    *,
    dt: float = 1e-3,
):
    """One semi-implicit step of length ``dt``; returns ``(state, FullContactInfo)``.

    ``wheel_torques``: (2,) N·m (left, right), each saturated at ``±params.torque_max``.
    """
    q, qd = state.q, state.qd
    tau = jnp.clip(wheel_torques, -params.torque_max, params.torque_max)
    m = mass_matrix(q, params)
    force = generalized_torque(tau) - bias_forces(q, qd, params)
    qd_free = qd + dt * jnp.linalg.solve(m, force)

    jac = contact_jacobian(q, params)
    w = jnp.linalg.solve(m, jac.T)  # (7, 4) velocity response to unit impulses
    g = jac @ w  # (4, 4) Delassus matrix
    v_free = jac @ qd_free

    points = wheel_contact_points(q, params)
    mu_l = friction_at(surface, points[0, 0], points[0, 1], smoothing.terrain)
    mu_r = friction_at(surface, points[1, 0], points[1, 1], smoothing.terrain)
    h = jnp.maximum(
        ground_height(surface, points[0, 0], smoothing.terrain),
        ground_height(surface, points[1, 0], smoothing.terrain),
    )
    gap = q[Z] - params.r - h
    target = jnp.where(gap > 0, -gap / dt, -PENETRATION_RECOVERY * gap / dt)
    scale = (params.m_body + 2.0 * params.m_wheel) * params.g * dt
    # (row, static coefficient, kinetic coefficient, share of the normal impulse)
    frictions = (
        (1, 0.5 * (mu_l[0] + mu_r[0]), 0.5 * (mu_l[1] + mu_r[1]), 1.0),
        (2, mu_l[0], mu_l[1], 0.5),
        (3, mu_r[0], mu_r[1], 0.5),
    )

    def sweep(_, lam):
        vn = v_free[0] + g[0] @ lam
        lam = lam.at[0].set(jnp.maximum(lam[0] - (vn - target) / g[0, 0], 0.0))
        for row, mu_s, mu_k, share in frictions:
            slip = v_free[row] + g[row] @ lam
            p_req = lam[row] - slip / g[row, row]
            p = friction_impulse(p_req[None], share * lam[0], mu_s, mu_k, smoothing.friction,
                                 share * scale)
            lam = lam.at[row].set(p[0])
        return lam

    lam = jax.lax.fori_loop(0, PGS_ITERATIONS, sweep, jnp.zeros(4), unroll=True)
    qd_new = qd_free + w @ lam
    new = FullState(q + dt * qd_new, qd_new)
    info = FullContactInfo(
        normal_force=lam[0] / dt,
        friction_force=jnp.stack([lam[2], lam[3]]) / dt,
        lateral_force=lam[1] / dt,
        mu_s=jnp.stack([mu_l[0], mu_r[0]]),
        mu_k=jnp.stack([mu_l[1], mu_r[1]]),
    )
    return new, info


def step(state, wheel_torques, params, surface, smoothing=EXACT_CONTACT, *, dt=1e-3):
    """One step of :func:`step_with_contact`, returning only the new state."""
    return step_with_contact(state, wheel_torques, params, surface, smoothing, dt=dt)[0]


def kinematics(prev: FullState, new: FullState, wheel_torques, normal_force,
               params: RobotParams, dt: float = 1e-3) -> PlantKinematics:
    """What the sensors see after the step ``prev -> new`` (accelerations of that step)."""
    e_f, _ = _frames(new.q[YAW])
    acc = (new.qd - prev.qd) / dt
    chassis_acc = jnp.dot(e_f[:2], acc[:2])
    return PlantKinematics(
        x=new.q[X],
        y=new.q[Y],
        yaw=new.q[YAW],
        v=jnp.dot(e_f[:2], new.qd[:2]),
        chassis_acc=chassis_acc,
        vertical_acc=acc[Z],
        pitch=new.q[PITCH],
        pitch_rate=new.qd[PITCH],
        pitch_acc=acc[PITCH],
        yaw_rate=new.qd[YAW],
        wheel_angle=new.q[WHEEL_L:],
        wheel_rate=new.qd[WHEEL_L:],
        wheel_torque=jnp.clip(wheel_torques, -params.torque_max, params.torque_max),
        airborne=normal_force <= 0.0,
        imu_acc=imu_acceleration(new.q[PITCH], new.qd[PITCH], acc[PITCH], chassis_acc, acc[Z],
                                 params.l_imu, params.g),
    )
