import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax.dynamics import linear
from twipjax.dynamics.params import paper_robot

P = paper_robot()
GAINS = jnp.array(linear.PAPER_GAINS)


def test_coefficients_match_appendix_a_except_c4():
    ours, paper = linear.coefficients(P), linear.paper_coefficients(P)
    for name in ("c1", "c2", "c3", "c5"):
        assert getattr(ours, name) == getattr(paper, name)
    assert ours.c4 == pytest.approx(paper.c4 * P.l)  # documented: the paper drops l


def test_transfer_functions_equal_state_space(key):
    a, b = linear.state_space(P)
    tfs = linear.transfer_functions(P, GAINS)
    for s in jax.random.normal(key, (5, 2)) @ jnp.array([1.0, 1j]) + 0.3:
        x = jnp.linalg.solve(s * jnp.eye(4) - a, b)
        assert complex(linear.evaluate(tfs["G_v"], s)) == pytest.approx(complex(x[2]), rel=1e-10)
        assert complex(linear.evaluate(tfs["G_theta"], s)) == pytest.approx(complex(x[1]), rel=1e-10)
    # RHP pole and RHP zero of G_v: unstable and non-minimum-phase
    assert np.max(np.roots(tfs["G_v"].den).real) > 0
    assert np.max(np.roots(tfs["G_v"].num).real) > 0


def test_closed_loop_matches_eigenvalues():
    a_cl, _ = linear.closed_loop_state_space(P, GAINS)
    eig = np.sort_complex(np.linalg.eigvals(np.asarray(a_cl)))
    roots = np.sort_complex(np.roots(np.asarray(linear.characteristic_polynomial(P, GAINS))))
    # the axle position x is not fed back: one extra eigenvalue at 0
    eig = eig[np.abs(eig) > 1e-9]
    np.testing.assert_allclose(eig, roots, rtol=1e-8)
    tfs = linear.transfer_functions(P, GAINS)
    s = 0.7 + 0.4j
    _, b_cl = linear.closed_loop_state_space(P, GAINS)
    x = np.linalg.solve(s * np.eye(5) - np.asarray(a_cl), np.asarray(b_cl))
    assert complex(linear.evaluate(tfs["H_vv"], s)) == pytest.approx(x[2], rel=1e-10)
    assert complex(linear.evaluate(tfs["H_theta_v"], s)) == pytest.approx(x[1], rel=1e-10)


def test_routh_agrees_with_roots(key):
    # separate keys for magnitudes and signs, so positive gains span the full magnitude range
    k_mag, k_sign = jax.random.split(key)
    gains = -jnp.exp(jax.random.uniform(k_mag, (300, 4), minval=-3, maxval=6))
    flip = jax.random.uniform(k_sign, (300, 4)) < 0.15
    gains = gains * jnp.where(flip, -1.0, 1.0)
    assert float(jnp.max(gains)) > 50.0  # a positive gain far above the old 0.19 ceiling
    routh = jax.vmap(lambda k: linear.is_stabilizing(k, P))(gains)
    for k, r in zip(np.asarray(gains), np.asarray(routh)):
        roots = np.roots(np.asarray(linear.characteristic_polynomial(P, k)))
        assert r == bool(np.all(roots.real < 0))
    assert 10 < int(jnp.sum(routh)) < 290  # both outcomes occur


def test_only_all_negative_gains_can_stabilise(key):
    """Sweep every sign pattern of [K_Pθ, K_Dθ, K_Pv, K_Iv] over 20k log-uniform magnitudes."""
    mags = jnp.exp(jax.random.uniform(key, (20000, 4), minval=-4, maxval=8))
    check = jax.jit(jax.vmap(lambda k: linear.is_stabilizing(k, P)))
    can_be_stable = {}
    for signs in itertools.product((-1.0, 1.0), repeat=4):
        can_be_stable[signs] = bool(jnp.any(check(mags * jnp.array(signs))))
    assert can_be_stable.pop((-1.0, -1.0, -1.0, -1.0))
    assert not any(can_be_stable.values()), can_be_stable
    assert bool(linear.is_stabilizing(GAINS, P))


def test_step_response_is_non_minimum_phase():
    t, v, theta = linear.step_response(P, GAINS, duration=60.0, dt=5e-3)
    early = t < 0.5
    assert float(jnp.min(jnp.where(early, v, 0.0))) < -0.05  # the wheels first roll back
    assert float(v[jnp.argmax(t > 0.02)]) < 0
    assert float(jnp.max(jnp.where(early, theta, 0.0))) > 0.05  # the body leans forward first
    assert float(v[-1]) == pytest.approx(1.0, abs=1e-2)
    assert float(theta[-1]) == pytest.approx(0.0, abs=1e-3)
