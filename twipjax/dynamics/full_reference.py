"""Reference (test-oracle) full TWIP model: autodiff Lagrangian, dense solve, PGS contacts.

This is the original full model, kept unchanged as the oracle for :mod:`twipjax.dynamics.full`
(the closed-form model every study uses). It shares that module's notation, state
(:class:`~twipjax.dynamics.full.FullState`, ``q = [X, Y, z, yaw, pitch, wheel_l, wheel_r]``, SI
units, forward lean positive, yaw counter-clockwise from above) and contact law; only the way the
step is computed differs:

* ``M = ∂²T/∂qd²`` and ``c = (∂/∂q ∂T/∂qd) qd − ∂T/∂q + ∂V/∂q`` by automatic differentiation of
  the Lagrangian :func:`twipjax.dynamics.full.kinetic_energy` − :func:`~twipjax.dynamics.full.
  potential_energy` (correct by construction);
* a dense 7 × 7 ``jnp.linalg.solve``;
* the four contact impulses by ``sweeps`` projected Gauss–Seidel sweeps (default
  :data:`PGS_ITERATIONS` = 12, what the model used before the closed form). A sweep contracts
  the error by about the Delassus matrix's off-diagonal ratio; in the states of
  ``tests/test_full_closed_form.py`` 12 sweeps were converged to 4e-15 m/s (4 sweeps: 5e-11).
  The agreement test runs 300.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from twipjax.dynamics.friction import EXACT_CONTACT, ContactSmoothing, friction_impulse
from twipjax.dynamics.full import (
    PITCH,
    WHEEL_L,
    WHEEL_R,
    FullContactInfo,
    FullState,
    contact_conditions,
    contact_jacobian,
    kinetic_energy,
    potential_energy,
)
from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.surface import Surface

PGS_ITERATIONS = 12
"""Default projected Gauss–Seidel sweeps over the four contact impulses in every step."""


def mass_matrix(q, params: RobotParams):
    """(7, 7) mass matrix ``∂²T/∂qd²`` by automatic differentiation."""
    return jax.hessian(kinetic_energy, argnums=1)(q, jnp.zeros_like(q), params)


def bias_forces(q, qd, params: RobotParams):
    """(7,) Coriolis, centrifugal and gravity terms ``c(q, qd)`` (``M qdd = Q − c``), by autodiff."""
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


def step_with_contact(
    state: FullState,
    wheel_torques,
    params: RobotParams,
    surface: Surface,
    smoothing: ContactSmoothing = EXACT_CONTACT,
    *,
    dt: float = 1e-3,
    sweeps: int = PGS_ITERATIONS,
):
    """One semi-implicit step of length ``dt`` with ``sweeps`` PGS sweeps; returns
    ``(state, FullContactInfo)``. ``wheel_torques``: (2,) N·m (left, right), each saturated at
    ``±params.torque_max``."""
    q, qd = state.q, state.qd
    tau = jnp.clip(wheel_torques, -params.torque_max, params.torque_max)
    m = mass_matrix(q, params)
    force = generalized_torque(tau) - bias_forces(q, qd, params)
    qd_free = qd + dt * jnp.linalg.solve(m, force)

    jac = contact_jacobian(q, params)
    w = jnp.linalg.solve(m, jac.T)  # (7, 4) velocity response to unit impulses
    g = jac @ w  # (4, 4) Delassus matrix
    v_free = jac @ qd_free

    mu_l, mu_r, target = contact_conditions(q, params, surface, smoothing, dt)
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

    lam = jax.lax.fori_loop(0, sweeps, sweep, jnp.zeros(4), unroll=sweeps <= 16)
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


def step(state, wheel_torques, params, surface, smoothing=EXACT_CONTACT, *, dt=1e-3,
         sweeps=PGS_ITERATIONS):
    """One step of :func:`step_with_contact`, returning only the new state."""
    return step_with_contact(state, wheel_torques, params, surface, smoothing, dt=dt,
                             sweeps=sweeps)[0]
