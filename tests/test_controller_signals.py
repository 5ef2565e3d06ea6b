"""The controller's internal recurrences against their closed forms on constant inputs.

``controller_step`` is fed hand-made measurement sequences (no plant), so that each recurrence
has an exact solution: the yaw-rate integral of a constant yaw-rate error, the first-order
low-pass of the friction in use μ̂ (eq. 10 over the normal force), the slip-ratio observer of
eq. (5) under an exponentially accelerating wheel, and the friction-adaptive threshold
η*_k = η* + k_μ μ̂_k + k_a d_k. One compiled scan (the parameters are traced) serves every test.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax.control.controller import (
    Reference,
    SwitchingParams,
    controller_step,
    init_state,
    paper_controller,
    switching_threshold,
)
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import Measurement

P = paper_robot()
DT = 1e-3  # s, the paper's control period
STEPS = 200  # periods of every sequence (one compile)
M_T = P.m_body + 2.0 * P.m_wheel  # kg, the mass eq. (5) and N̂ use
# Recurrences against their closed forms: float64 rounding accumulated over 200 periods
# (measured 1.3e-15 on u_yaw, 9e-17 on μ̂)
RECURRENCE_TOL = 1e-12  # N·m, rad, 1
# ω and ω̇ from first and second differences of cumulative encoder angles (rounding 1e-16 rad over
# dt and dt²): measured 2.4e-14 and 7e-12 relative
WHEEL_RATE_RTOL = 1e-12
WHEEL_ACC_RTOL = 1e-10
OBSERVER_TOL = 1e-12  # λ̂ over 200 periods: measured 3.1e-14
EXACT_RTOL = 1e-14  # one or two float64 operations
# the discrete low-pass after τ_μ/dt = 50 periods, 1 − (50/51)^50 = 0.6285, against the
# continuous 1 − e⁻¹ = 0.6321
ONE_TAU_RTOL = 0.01


@jax.jit
def run(params, state, measurements, references):
    """``controller_step`` over a sequence: ((n, 2) torques, ControllerInfo with an (n,) axis)."""

    def body(s, xs):
        torques, s, info = controller_step(s, xs[0], xs[1], params)
        return s, (torques, info, s)

    _, out = jax.lax.scan(body, state, (measurements, references))
    return out


def at_rest(n=STEPS, **fields):
    """(n,) measurements of an upright robot at rest, with ``fields`` (each (n,) or (n, 2))."""
    base = dict(imu_acc=jnp.tile(jnp.array([0.0, -P.g]), (n, 1)), pitch=jnp.zeros(n),
                pitch_rate=jnp.zeros(n), yaw_rate=jnp.zeros(n), encoder=jnp.zeros((n, 2)),
                motor_torque=jnp.zeros((n, 2)))
    base.update({k: jnp.asarray(v, dtype=float) for k, v in fields.items()})
    return Measurement(**base)


def references(v_ref=0.0, yaw_rate_ref=0.0, n=STEPS):
    return Reference(jnp.zeros(n) + v_ref, jnp.zeros(n) + yaw_rate_ref)


def first(meas):
    return jax.tree.map(lambda x: x[0], meas)


def test_yaw_integral_of_a_constant_yaw_rate_error():
    """With ψ̇_ref = 0 and the gyro reading a constant counter-clockwise ψ̇ = 0.2 rad/s, the error
    e = −0.2 rad/s integrates to ∫e = −0.2 k dt after k periods, and the yaw PI command
    u_yaw = K_Pψ e + K_Iψ ∫e grows clockwise (negative) by K_Iψ |e| per second: the right wheel is
    braked and the left one driven, τ_R − τ_L = u_yaw, to turn the robot back."""
    c = paper_controller("proposed")
    yaw_rate = 0.2  # rad/s
    meas = at_rest(yaw_rate=jnp.full(STEPS, yaw_rate))
    torques, info, states = run(c, init_state(first(meas), c), meas, references())
    k = np.arange(1, STEPS + 1)
    e = -yaw_rate
    np.testing.assert_allclose(states.yaw_integral, e * k * DT, rtol=0, atol=RECURRENCE_TOL)
    u_yaw = c.yaw_gains[0] * e + c.yaw_gains[1] * e * k * DT
    np.testing.assert_allclose(info.u_yaw, u_yaw, rtol=0, atol=RECURRENCE_TOL)
    assert np.all(np.diff(np.asarray(info.u_yaw)) < 0)  # the integral action keeps growing
    np.testing.assert_allclose(torques[:, 1] - torques[:, 0], u_yaw, rtol=0, atol=RECURRENCE_TOL)
    # a counter-clockwise set-point on a robot that does not turn: the mirror image
    _, info2, states2 = run(c, init_state(first(at_rest()), c), at_rest(),
                            references(yaw_rate_ref=yaw_rate))
    np.testing.assert_allclose(states2.yaw_integral, -np.asarray(states.yaw_integral),
                               rtol=0, atol=RECURRENCE_TOL)
    assert float(info2.u_yaw[-1]) > float(info2.u_yaw[0]) > 0


def test_friction_estimate_is_a_first_order_low_pass_of_friction_in_use():
    """A constant measured torque τ on still wheels (ω̇ = 0) at upright rest: eq. (10) gives
    F̂_d = τ / r, the normal force is the weight m_t g, so the friction in use is
    μ = τ / (r m_t g); from μ̂_0 = 0 the low-pass with β = dt / (τ_μ + dt) is
    μ̂_k = μ (1 − (1 − β)^k), reaching 1 − e⁻¹ of μ after about one time constant τ_μ."""
    tau_mu = 0.05  # s, the default friction_time_constant
    c = paper_controller("proposed", switching=SwitchingParams(friction_time_constant=tau_mu))
    torque = 3.0  # N·m, total (1.5 per wheel)
    meas = at_rest(motor_torque=jnp.full((STEPS, 2), torque / 2))
    _, info, _ = run(c, init_state(first(meas), c), meas, references())
    mu = torque / (P.r * M_T * P.g)
    beta = DT / (tau_mu + DT)
    k = np.arange(1, STEPS + 1)
    closed = mu * (1.0 - (1.0 - beta) ** k)
    np.testing.assert_allclose(info.friction_estimate, closed, rtol=0, atol=RECURRENCE_TOL)
    np.testing.assert_allclose(info.driving_force, torque / P.r, rtol=EXACT_RTOL)
    assert np.all(np.asarray(info.friction_estimate) < mu)  # approaches from below, never past
    one_tau = int(round(tau_mu / DT))
    assert float(info.friction_estimate[one_tau - 1]) == pytest.approx(mu * (1 - np.exp(-1)),
                                                                       rel=ONE_TAU_RTOL)


def test_slip_observer_of_eq_5_against_its_closed_form():
    """Wheels accelerating exponentially, ω_k = ω_0 q^k (so ω̇/ω = a = (1 − 1/q)/dt exactly for
    the backward difference), under a measured torque proportional to ω, τ_k = c ω_k: eq. (5),
    λ̇ = −a λ + (1 + 2J_W/(m r²)) a − c/(m r²), is linear with constant coefficients and its
    forward-Euler solution from λ̂_0 = 0 is λ̂_k = λ∞ (1 − (1 − a dt)^k), with
    λ∞ = 1 + 2J_W/(m r²) − c/(m r² a). With the torque a gripping wheel needs for that
    acceleration, c = (2 J_W + m r²) a, λ∞ = 0: no slip is read as no slip."""
    c = paper_controller("proposed")
    inertia = 2.0 * P.J_wheel
    omega0, q = 5.0, 1.005  # rad/s (above the observer's 1 rad/s floor), growth per period
    a = (1.0 - 1.0 / q) / DT
    omega = omega0 * q ** np.arange(1, STEPS + 1)
    # relative encoders (pitch fixed at 0) such that Δφ_rel / dt = ω_k from the initial state,
    # whose remembered reading is dt ω_0 behind the first one (init_state)
    encoder = -DT * omega0 + DT * np.cumsum(omega)
    gripping = (inertia + M_T * P.r**2) * a
    k = np.arange(1, STEPS + 1)
    for gain, lam_inf in ((gripping, 0.0),
                          (0.5 * gripping, 0.5 * (1.0 + inertia / (M_T * P.r**2)))):
        meas = at_rest(encoder=np.column_stack([encoder, encoder]),
                       motor_torque=np.column_stack([gain * omega / 2, gain * omega / 2]))
        state0 = init_state(first(at_rest()), c, wheel_rate=(omega0, omega0))
        _, info, states = run(c, state0, meas, references())
        np.testing.assert_allclose(states.wheel_rate[:, 0], omega, rtol=WHEEL_RATE_RTOL)
        np.testing.assert_allclose(info.wheel_acc[:, 0], a * omega, rtol=WHEEL_ACC_RTOL)
        closed = lam_inf * (1.0 - (1.0 - a * DT) ** k)
        np.testing.assert_allclose(info.slip_observer, closed, rtol=0, atol=OBSERVER_TOL)
    assert float(info.slip_observer[-1]) > 0.5 * lam_inf  # it moved most of the way


def test_adaptive_threshold_is_eta_star_plus_friction_and_demand_terms():
    """η*_k = η* + k_μ μ̂_k + k_a d_k with d = |u_vel| / (((m_B + 2 m_W) r² + 2 J_W) ω̇_max): by
    hand from scalars, and in the controller on a constant-torque, constant-speed-error sequence
    (μ̂_k from its closed form above, u_vel = K_Pv e_v + K_Iv k dt e_v with the wheels still)."""
    sw = SwitchingParams(friction_gain=0.4, demand_gain=0.3)
    c = paper_controller("proposed", switching=sw)
    norm = (M_T * P.r**2 + 2.0 * P.J_wheel) * P.wheel_acc_max
    # by hand: η* = 0.1, μ̂ = 0.2, d = 0.5 → 0.1 + 0.08 + 0.15
    assert float(switching_threshold(0.2, 0.5, c)) == pytest.approx(0.33, rel=EXACT_RTOL)
    assert float(switching_threshold(0.2, 0.5, c, eta_threshold=0.05)) == pytest.approx(
        0.28, rel=EXACT_RTOL)
    torque, v_ref = 3.0, 0.4  # N·m total, m/s
    meas = at_rest(motor_torque=jnp.full((STEPS, 2), torque / 2))
    _, info, _ = run(c, init_state(first(meas), c), meas, references(v_ref=v_ref))
    k = np.arange(1, STEPS + 1)
    mu = torque / (P.r * M_T * P.g) * (1.0 - (1.0 - DT / (sw.friction_time_constant + DT)) ** k)
    u_vel = c.gains[2] * v_ref + c.gains[3] * v_ref * k * DT
    np.testing.assert_allclose(info.u_vel_command, u_vel, rtol=0, atol=RECURRENCE_TOL)
    threshold = c.eta_threshold + sw.friction_gain * mu + sw.demand_gain * np.abs(u_vel) / norm
    np.testing.assert_allclose(info.threshold, threshold, rtol=0, atol=RECURRENCE_TOL)
    assert np.all(np.asarray(info.threshold) > c.eta_threshold)  # both terms only raise η*
