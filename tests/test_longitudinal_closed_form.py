"""The slip model's continuous-time accelerations with a nonzero friction force, in closed form.

``longitudinal.accelerations(state, τ, F, params)`` solves the three equations of motion of the
module docstring for (ẍ, θ̈, φ̈) given a total torque τ and a ground friction force F (positive
forward). The time stepper only ever calls it with F = 0 (friction enters as an impulse), so
these tests pin its F-dependence directly: the equations of motion hold with F ≠ 0, the response
to a pure push at the contact is the hand-solved one, its derivative in F is the impulse response
the stepper uses, and the friction force that keeps the wheel rolling gives eq. (1) exactly.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.params import paper_robot

P = paper_robot()
M_T = P.m_body + 2.0 * P.m_wheel  # kg, translating mass
I_P = P.I_pitch + P.m_body * P.l**2  # kg·m², pendulum inertia about the axle
B = P.m_body * P.l  # kg·m
# Residuals of the equations of motion: float64 rounding of a 2x2 solve with O(10²) N terms
EOM_TOL = 1e-10  # N, N·m
ACC_RTOL = 1e-12  # relative, closed forms against the solver
# Differences of two solves (cancellation) and an F* solved from them: measured below 1e-12
SOLVE_TOL = 1e-9  # m/s², rad/s², N (relative and absolute)


def _state(pitch, v, pitch_rate, wheel_rate):
    z = jnp.zeros(())
    return lon.LongitudinalState(z, z + pitch, z, z + v, z + pitch_rate, z + wheel_rate)


def test_equations_of_motion_hold_with_a_friction_force(key):
    """m_t ẍ + b cosθ θ̈ − b sinθ θ̇² = F, b cosθ ẍ + I_p θ̈ − b g sinθ = −τ and 2 J_W φ̈ = τ − r F
    at random states, torques and friction forces up to ±60 N (about a quarter of the weight)."""
    for k in jax.random.split(key, 25):
        pitch, v, rate, w, tau, force = jax.random.uniform(k, (6,), minval=-1.0, maxval=1.0)
        s = _state(0.8 * pitch, v, 3.0 * rate, 10.0 * w)
        tau, force = 20.0 * tau, 60.0 * force
        ax, ath, aphi = lon.accelerations(s, tau, force, P)
        sn, cs = jnp.sin(s.pitch), jnp.cos(s.pitch)
        horizontal = M_T * ax + B * cs * ath - B * sn * s.pitch_rate**2
        pendulum = B * cs * ax + I_P * ath - B * P.g * sn
        assert abs(float(horizontal - force)) < EOM_TOL
        assert abs(float(pendulum + tau)) < EOM_TOL
        assert abs(float(2.0 * P.J_wheel * aphi - (tau - P.r * force))) < EOM_TOL


def test_a_forward_push_at_rest_accelerates_the_axle_and_tips_the_body_back():
    """Upright at rest with no torque, a forward ground force F gives (hand solution of the 2×2
    system) ẍ = I_p F / (m_t I_p − b²) > 0, θ̈ = −b F / (m_t I_p − b²) < 0 (the body lags behind
    the pushed axle) and φ̈ = −r F / (2 J_W) (the same force brakes the wheels)."""
    force = 25.0  # N
    det = M_T * I_P - B**2
    ax, ath, aphi = lon.accelerations(_state(0.0, 0.0, 0.0, 0.0), 0.0, force, P)
    assert float(ax) == pytest.approx(I_P * force / det, rel=ACC_RTOL)
    assert float(ath) == pytest.approx(-B * force / det, rel=ACC_RTOL)
    assert float(aphi) == pytest.approx(-P.r * force / (2.0 * P.J_wheel), rel=ACC_RTOL)
    assert float(ax) > 0 > float(ath)


def test_friction_derivative_is_the_steppers_impulse_response(key):
    """∂(ẍ, θ̈, φ̈)/∂F = (I_p/det, −b cosθ/det, −r/(2 J_W)) with det = m_t I_p − (b cosθ)²: the
    per-unit-impulse response ``(dv, dth, dw)`` that ``step_with_contact`` applies to the
    friction impulse, at any state and torque; the accelerations are affine in F."""
    jac = jax.jacobian(lambda f, s, t: jnp.stack(lon.accelerations(s, t, f, P)))
    for k in jax.random.split(key, 10):
        pitch, v, rate, tau = jax.random.uniform(k, (4,), minval=-1.0, maxval=1.0)
        s = _state(0.8 * pitch, v, 3.0 * rate, v / P.r)
        cs = jnp.cos(s.pitch)
        det = M_T * I_P - (B * cs) ** 2
        expected = np.array([I_P / det, -B * cs / det, -P.r / (2.0 * P.J_wheel)])
        np.testing.assert_allclose(jac(0.0, s, 10.0 * tau), expected, rtol=ACC_RTOL)
        # affine: the response to F is F times the derivative
        a0 = np.array(lon.accelerations(s, 10.0 * tau, 0.0, P))
        a1 = np.array(lon.accelerations(s, 10.0 * tau, 30.0, P))
        np.testing.assert_allclose(a1 - a0, 30.0 * expected, rtol=SOLVE_TOL, atol=SOLVE_TOL)


def test_the_rolling_friction_force_gives_eq_1(key):
    """The friction force F* that makes ẍ = r φ̈ (rolling without slip), solved from the affine
    dependence on F, gives the ẍ and θ̈ of the paper's no-slip eq. (1) (eliminating F from the
    three equations is how eq. (1) is derived), and F* balances the wheel equation
    2 J_W ẍ / r² = τ / r − F*."""
    for k in jax.random.split(key, 10):
        pitch, v, rate, tau = jax.random.uniform(k, (4,), minval=-1.0, maxval=1.0)
        s = _state(0.6 * pitch, v, 2.0 * rate, v / P.r)
        tau = 12.0 * tau

        def slip_acc(f, s=s, tau=tau):  # ẍ − r φ̈ under a friction force f
            ax, _, aphi = lon.accelerations(s, tau, f, P)
            return ax - P.r * aphi

        f0, f1 = slip_acc(0.0), slip_acc(1.0)
        f_star = -f0 / (f1 - f0)  # affine in F
        ax, ath, aphi = lon.accelerations(s, tau, f_star, P)
        ax1, ath1 = lon.no_slip_accelerations(s, tau, P)
        assert float(ax) == pytest.approx(float(ax1), rel=SOLVE_TOL, abs=SOLVE_TOL)
        assert float(ath) == pytest.approx(float(ath1), rel=SOLVE_TOL, abs=SOLVE_TOL)
        assert float(2.0 * P.J_wheel * ax / P.r**2) == pytest.approx(
            float(tau / P.r - f_star), rel=SOLVE_TOL, abs=SOLVE_TOL)
