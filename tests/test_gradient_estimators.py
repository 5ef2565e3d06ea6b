"""Gradient estimators (twipjax.optimize.gradient_estimators) on known functions, and the
rollout accounting; ES wrappers (twipjax.optimize.evolution) on a quadratic. Cheap: no plant."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax.optimize import evolution as evo
from twipjax.optimize import gradient_estimators as ge

A = jnp.diag(jnp.array([1.0, 2.0, 3.0, 0.5]))
X = jnp.array([0.3, -0.2, 0.5, 1.0])


def quad(x):
    return 0.5 * x @ A @ x


def step_fn(x):
    """A quadratic plus a jump of 1 at x_0 = 0; its 'pathwise' gradient (the quadratic's) misses
    the jump, like a relaxation that does not see a switch."""
    return quad(x) + jnp.where(x[0] > 0, 1.0, 0.0)


def batched(f):
    return jax.vmap(f)


def grad_rows(X):
    return jax.vmap(quad)(X), jax.vmap(jax.grad(quad))(X)


def test_zeroth_order_matches_the_true_gradient_within_its_sampling_error(key):
    # on a quadratic the Gaussian smoothing has the same gradient: A x
    n_samples, sigma = 4000, 0.1
    points, eps = ge.smoothing_points(key, X, sigma, n_samples)
    g, per_pair = ge.zeroth_order(jax.vmap(quad)(points), eps, sigma)
    se = np.sqrt(np.var(np.asarray(per_pair), axis=0, ddof=1) / per_pair.shape[0])
    err = np.abs(np.asarray(g - A @ X))
    assert np.all(err < 4 * se), (err, se)  # within 4 standard errors, each coordinate
    assert np.all(se < 0.1)  # and the error bar is tight enough to mean something
    # a flipped sign in the estimator is caught
    assert np.all(np.abs(np.asarray(-g - A @ X)) > 4 * se)


def test_first_order_and_pathwise_are_exact_on_a_quadratic(key):
    loss, g, count, info = ge.estimate("pathwise", key, X, 0.1, 8, batched(quad), grad_rows)
    np.testing.assert_allclose(g, A @ X, rtol=1e-6)
    assert info is None and count == ge.RolloutCount(gradient=8)
    loss, g1, count, _ = ge.estimate("first_order", key, X, 0.1, 2000, batched(quad), grad_rows)
    # mean of A (x + σε): A x within σ |A| / sqrt(N) x 4
    assert np.max(np.abs(np.asarray(g1 - A @ X))) < 4 * 0.1 * 3 / np.sqrt(1000)


def test_alpha_order_trusts_a_reliable_gradient(key):
    _, g, count, info = ge.estimate("alpha_order", key, X, 0.1, 200, batched(quad), grad_rows)
    assert count == ge.RolloutCount(forward=200, gradient=200)
    assert float(info.alpha) > 0.95, info  # first order has far less variance, and no bias
    assert float(info.alpha) <= 1.0


def test_alpha_order_falls_back_to_zeroth_order_on_a_jump(key):
    x = X.at[0].set(0.0)  # on the jump
    sigma = 0.1
    _, g, _, info = ge.estimate("alpha_order", key, x, sigma, 4000, batched(step_fn), grad_rows)
    assert float(info.alpha) < 0.2, info  # against > 0.95 on the smooth quadratic
    # the smoothed jump's slope: 1 · φ(0)/σ along x_0, which the blend must carry
    expected0 = float((A @ x)[0]) + 1.0 / (np.sqrt(2 * np.pi) * sigma)
    assert abs(float(g[0]) - expected0) < 0.25 * expected0
    # the plain pathwise gradient misses it entirely
    _, gp, _, _ = ge.estimate("pathwise", key, x, sigma, 4, batched(step_fn), grad_rows)
    assert abs(float(gp[0]) - float((A @ x)[0])) < 1e-6


def test_alpha_blend_rule_cases():
    rng = np.random.default_rng(0)
    z0 = jnp.asarray(rng.normal(size=(50, 3)) + 1.0)
    z1 = jnp.asarray(1.0 + 0.01 * rng.normal(size=(50, 3)))
    _, info = ge.alpha_blend(z0, z1)
    v0, v1 = float(info.var_zeroth), float(info.var_first)
    np.testing.assert_allclose(float(info.alpha), v0 / (v0 + v1), rtol=1e-6)  # the bound holds
    _, info = ge.alpha_blend(z0, z1 + 10.0)  # a large gap: α from the bound, (γ − ε)/gap
    np.testing.assert_allclose(float(info.alpha), float(info.confidence) / float(info.gap),
                               rtol=1e-6)


def test_rollout_counts_are_what_the_estimators_spent(key):
    calls = {"forward": 0, "gradient": 0}

    def fwd(P):
        calls["forward"] += P.shape[0]
        return jax.vmap(quad)(P)

    def grd(P):
        calls["gradient"] += P.shape[0]
        return grad_rows(P)

    total = ge.RolloutCount()
    for kind in ge.KINDS:
        _, _, c, _ = ge.estimate(kind, key, X, 0.1, 6, fwd, grd)
        total = ge.RolloutCount(total.forward + c.forward, total.gradient + c.gradient)
    assert total == ge.RolloutCount(forward=calls["forward"], gradient=calls["gradient"])
    assert total == ge.RolloutCount(forward=12, gradient=18)
    # env-steps: forward H, gradient 2H, per example
    assert ge.env_steps(total, periods=100, batch=3) == 3 * 100 * (12 + 2 * 18)


def test_bad_input_is_refused(key):
    with pytest.raises(ValueError, match="estimator"):
        ge.estimate("nope", key, X, 0.1, 4, batched(quad), grad_rows)
    with pytest.raises(ValueError, match="even"):
        ge.smoothing_points(key, X, 0.1, 3)
    with pytest.raises(ValueError, match="sigma"):
        ge.smoothing_points(key, X, 0.0, 4)
    with pytest.raises(ValueError, match="periods"):
        ge.env_steps(ge.RolloutCount(1, 0), -1)
    with pytest.raises(ValueError, match="sigma0"):
        evo.pycma_ipop(np.zeros(3), -1.0, 0)


def _minimise(es, key, f, gens):
    state = es.init(key)
    for _ in range(gens):
        key, k = jax.random.split(key)
        pop, state = es.ask(k, state)
        state = es.tell(pop, np.asarray(jax.vmap(f)(jnp.asarray(pop, jnp.float32))), state)
    return np.asarray(es.mean(state))


def test_pycma_ipop_is_reproducible_from_every_seed_zero_included(key):
    """pycma itself reads seed 0 as "from the clock"; ours is a fixed seed like any other."""
    x0 = np.asarray(X, float)

    def first_population(seed):
        es = evo.pycma_ipop(x0, 0.2, seed=seed)
        return np.asarray(es.ask(key, es.init(None))[0])

    for seed in (0, 1):
        np.testing.assert_array_equal(first_population(seed), first_population(seed))
    assert not np.array_equal(first_population(0), first_population(1))
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="seed"):
            evo.pycma_ipop(x0, 0.2, seed=bad)


def test_pycma_ipop_minimises_and_has_the_default_population(key):
    x0 = np.asarray(X, float)
    es = evo.pycma_ipop(x0, 0.2, seed=1)
    assert es.popsize(es.init(None)) == 4 + int(3 * np.log(4)) == 8
    xm = _minimise(es, key, quad, 40)
    assert float(quad(jnp.asarray(xm))) < 1e-3 * float(quad(X))


@pytest.mark.parametrize("method", sorted(evo.EVOSAX_METHODS))
def test_evosax_methods_minimise(method, key):
    why = evo.evosax_available()
    if why:
        pytest.skip(why)
    es = evo.evosax_es(method, np.asarray(X, float), 0.1, 16, lr=0.05)
    state = es.init(key)
    f = jax.jit(jax.vmap(quad))
    for _ in range(40):
        key, k = jax.random.split(key)
        if method == "guided_es":
            state = state._replace(grad=jax.grad(quad)(jnp.asarray(es.mean(state))))
        pop, state = es.ask(k, state)
        state = es.tell(pop, f(pop), state)
    assert float(quad(jnp.asarray(es.mean(state)))) < 0.2 * float(quad(X))
