"""The linear state-space model of §2.2 against kinematics and the transfer functions of eq. (2).

``state_space`` returns (A, B) for the state ``[x, θ, V, θ̇]``. Its first two rows are kinematics
(ẋ = V, θ̇ = θ̇), which the pitch and velocity transfer functions G_θ and G_v never see (x feeds
nothing back). These tests pin the position row through the position transfer function
X/τ = G_v(s) / s, the free (torque-less) motion of a robot rolling upright, and a
finite-difference linearisation of the nonlinear no-slip model; and the LQI model's rows through
their definition from the same plant.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax.dynamics import linear
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.params import paper_robot

P = paper_robot()
TF_RTOL = 1e-10  # relative: float64 solve of (sI − A) against the rational function
EXPM_TOL = 1e-12  # m, rad, m/s, rad/s: matrix exponential of a nilpotent-plus-hyperbolic A
FD_STEP = 1e-6  # state units: central differences of the nonlinear model
FD_TOL = 1e-7  # central-difference error O(h²) and rounding O(ε/h) on O(100) entries
REARRANGE_TOL = 1e-12  # the same float64 products in another order


def test_position_transfer_function_is_velocity_over_s(key):
    """X(s)/τ(s) = G_v(s) / s: the axle position is the integral of the chassis velocity, with
    G_v = (c3 s² − c4) / (s (c1 s² − c2)) of eq. (2)."""
    a, b = linear.state_space(P)
    g_v = linear.transfer_functions(P)["G_v"]
    for s in jax.random.normal(key, (6, 2)) @ jnp.array([1.0, 1j]) + 0.4:
        x = jnp.linalg.solve(s * jnp.eye(4) - a, b)
        assert complex(x[0]) == pytest.approx(complex(linear.evaluate(g_v, s) / s), rel=TF_RTOL)
        assert complex(x[0]) == pytest.approx(complex(x[2] / s), rel=TF_RTOL)
        assert complex(x[1]) == pytest.approx(complex(x[3] / s), rel=TF_RTOL)


def test_upright_coasting_covers_v_t():
    """Upright with no torque, a robot rolling at V0 is an equilibrium of the pitch dynamics:
    exp(A t) [x0, 0, V0, 0] = [x0 + V0 t, 0, V0, 0] exactly (it covers V0 t metres)."""
    a, _ = linear.state_space(P)
    x0, v0 = 0.3, 0.8  # m, m/s
    for t in (0.1, 1.0, 2.5):
        z = jax.scipy.linalg.expm(a * t) @ jnp.array([x0, 0.0, v0, 0.0])
        np.testing.assert_allclose(z, [x0 + v0 * t, 0.0, v0, 0.0], atol=EXPM_TOL)


def test_state_space_is_the_finite_difference_linearisation_of_eq_1():
    """A and B are the central-difference Jacobians at upright rest of the nonlinear no-slip
    model ``d/dt [x, θ, V, θ̇] = [V, θ̇, ẍ, θ̈]`` with (ẍ, θ̈) of eq. (1)."""

    def f(z, tau):
        s = lon.LongitudinalState(z[0], z[1], 0.0, z[2], z[3], z[2] / P.r)
        ax, ath = lon.no_slip_accelerations(s, tau, P)
        return np.array([z[2], z[3], float(ax), float(ath)])

    a, b = (np.asarray(m) for m in linear.state_space(P))
    fd_a = np.column_stack([(f(FD_STEP * e, 0.0) - f(-FD_STEP * e, 0.0)) / (2 * FD_STEP)
                            for e in np.eye(4)])
    fd_b = (f(np.zeros(4), FD_STEP) - f(np.zeros(4), -FD_STEP)) / (2 * FD_STEP)
    np.testing.assert_allclose(a, fd_a, atol=FD_TOL)
    np.testing.assert_allclose(b, fd_b, atol=FD_TOL)
    np.testing.assert_array_equal(a[:2], [[0, 0, 1, 0], [0, 0, 0, 1]])  # kinematics, exactly


def test_lqi_model_is_the_plant_in_error_coordinates():
    """For z = [θ, V − V_ref, θ̇, ∫(V − V_ref)] with V_ref constant: θ' = θ̇, e' = V̇, θ̈ as the
    plant's, ξ' = e — so A_z z + B_z τ equals the plant's (A x + B τ) rearranged, at any point."""
    a, b = (np.asarray(m) for m in linear.state_space(P))
    a_z, b_z = (np.asarray(m) for m in linear.lqi_state_space(P))
    rng = np.random.default_rng(7)
    for _ in range(5):
        x_pos, theta, v, rate, xi, tau, v_ref = rng.uniform(-1, 1, 7)
        x = np.array([x_pos, theta, v, rate])
        x_dot = a @ x + b * tau
        z = np.array([theta, v - v_ref, rate, xi])
        z_dot = a_z @ z + b_z * tau
        np.testing.assert_allclose(z_dot, [x_dot[1], x_dot[2], x_dot[3], v - v_ref], rtol=REARRANGE_TOL,
                                   atol=REARRANGE_TOL)
