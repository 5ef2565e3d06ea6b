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
    assert total == ge.RolloutCount(forward=18, gradient=24)
    # env-steps: forward H, gradient 2H, per example
    assert ge.env_steps(total, periods=100, batch=3) == 3 * 100 * (18 + 2 * 24)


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


# --- inverse-variance weighting ---------------------------------------------------------------


def test_inverse_variance_weights_by_the_variances():
    rng = np.random.default_rng(1)
    z0 = jnp.asarray(rng.normal(size=(40, 3)) * 2.0 + 1.0)  # noisy
    z1 = jnp.asarray(rng.normal(size=(40, 3)) * 0.5 + 1.5)  # quiet (and off by 0.5)
    g, info = ge.inverse_variance_blend(z0, z1)
    v0 = np.sum(np.var(np.asarray(z0), axis=0, ddof=1)) / 40
    v1 = np.sum(np.var(np.asarray(z1), axis=0, ddof=1)) / 40
    a = v0 / (v0 + v1)
    np.testing.assert_allclose(float(info.alpha), a, rtol=1e-10)
    np.testing.assert_allclose(float(info.var_zeroth), v0, rtol=1e-10)
    np.testing.assert_allclose(float(info.var_first), v1, rtol=1e-10)
    np.testing.assert_allclose(g, a * np.mean(z1, 0) + (1 - a) * np.mean(z0, 0), rtol=1e-10)
    np.testing.assert_allclose(float(info.gap), np.linalg.norm(np.mean(z1, 0) - np.mean(z0, 0)),
                               rtol=1e-10)
    assert 0.9 < float(info.alpha) < 1.0  # 16x less variance: mostly the first-order estimate
    # unlike α-order it ignores the bias: the gap that makes α-order fall back does not matter
    _, far = ge.inverse_variance_blend(z0, z1 + 10.0)
    np.testing.assert_allclose(float(far.alpha), float(info.alpha), rtol=1e-10)
    _, bounded = ge.alpha_blend(z0, z1 + 10.0)
    assert float(bounded.alpha) < 0.5 * float(far.alpha)


def test_inverse_variance_is_unbiased_and_mostly_first_order_on_a_quadratic(key):
    # both estimates unbiased for A x on a quadratic: the blend is too, and tighter than either
    _, g, count, info = ge.estimate("inverse_variance", key, X, 0.1, 400, batched(quad), grad_rows)
    assert count == ge.RolloutCount(forward=400, gradient=400)
    assert float(info.alpha) > 0.95
    assert np.max(np.abs(np.asarray(g - A @ X))) < 4 * 0.1 * 3 / np.sqrt(200)


# --- truncated backpropagation primitives -----------------------------------------------------


def test_stop_gradient_where_cuts_only_where_told():
    def f(c, x):
        t = ge.stop_gradient_where(c, {"a": x, "flag": jnp.array(True), "n": jnp.array(3)})
        return t["a"] ** 2 + 3.0 * x

    x = jnp.array(2.0)
    assert float(jax.grad(f, argnums=1)(jnp.array(False), x)) == 2 * 2.0 + 3.0
    assert float(jax.grad(f, argnums=1)(jnp.array(True), x)) == 3.0  # only the uncut path
    assert float(f(jnp.array(True), x)) == float(f(jnp.array(False), x)) == 10.0  # values kept


def test_window_end_marks_the_last_period_of_each_window():
    ks = jnp.arange(10)
    np.testing.assert_array_equal(ge.window_end(ks, 3), [0, 0, 1, 0, 0, 1, 0, 0, 1, 0])
    np.testing.assert_array_equal(ge.window_end(ks, 1), np.ones(10, bool))
    assert not np.any(ge.window_end(ks, 0)) and not np.any(ge.window_end(ks, -2))
    np.testing.assert_array_equal(jax.jit(ge.window_end)(ks, jnp.array(4)),
                                  [0, 0, 0, 1, 0, 0, 0, 1, 0, 0])  # traced K


def test_contact_mode_and_switch():
    np.testing.assert_array_equal(ge.contact_mode(jnp.array([0.0, 2e-3, -2e-3, 1e-3]), 1e-3),
                                  [False, True, True, False])
    assert not bool(ge.contact_switched(jnp.array([True, False]), jnp.array([True, False])))
    assert bool(ge.contact_switched(jnp.array([True, False]), jnp.array([True, True])))
    assert bool(ge.contact_switched(jnp.array([True, False]), jnp.array([False, False])))


def test_quadratic_value():
    p = jnp.array([[2.0, 0.5], [0.5, 1.0]])
    z = jnp.array([1.0, -2.0])
    assert float(ge.quadratic_value(z, p)) == 2.0 - 2.0 + 4.0
    np.testing.assert_allclose(jax.grad(ge.quadratic_value)(z, p), 2 * p @ z)


def test_anneal_is_geometric_from_start_to_end():
    assert ge.anneal(0.0, 0.1, 0.01) == 0.1
    assert ge.anneal(1.0, 0.1, 0.01) == pytest.approx(0.01, rel=1e-12)
    assert ge.anneal(0.5, 0.1, 0.01) == pytest.approx(np.sqrt(0.1 * 0.01), rel=1e-12)
    assert ge.anneal(2.0, 0.1, 0.01) == pytest.approx(0.01) and ge.anneal(-1, 0.1, 0.01) == 0.1
    assert ge.anneal(0.25, 0.02, 0.005) == pytest.approx(0.02 * 0.25 ** 0.25, rel=1e-12)
    with pytest.raises(ValueError, match="anneal"):
        ge.anneal(0.5, 0.1, 0.0)
    with pytest.raises(ValueError, match="anneal"):
        ge.anneal(0.5, -0.1, 0.01)
    with pytest.raises(ValueError, match="anneal"):
        ge.anneal(0.5, 0.0, 0.01)  # a zero start has no geometric path either


# --- windowed backpropagation on a linear-quadratic problem with a known gradient -------------
#
# x_{k+1} = a x_k + b u_k, u_k = -θ x_k, cost c_k = x_{k+1}²; the truncated estimator with
# windows of K and terminal value V(x) = p x² at each window end (not at the horizon) is
# d/dθ [Σ_k c_k + Σ_cuts p x_cut²] with every window's first state a constant. Closed form: within
# a window starting at x_s (a constant) with closed-loop factor φ = a − bθ, x_{s+j} = φ^j x_s, so
# d x_{s+j} / dθ = −b j φ^(j−1) x_s.

LQ_A, LQ_B, LQ_X0 = 1.02, 0.5, 1.0


def _lq_truncated_loss(theta, horizon, window, p, switch_at=()):
    def body(carry, k):
        x, cut, values = carry
        x = ge.stop_gradient_where(cut, x)
        x_new = (LQ_A - LQ_B * theta) * x
        cut_next = (ge.window_end(k, window) | jnp.isin(k, jnp.asarray(switch_at, int))) \
            & (k + 1 < horizon)
        values = values + jnp.where(cut_next, ge.quadratic_value(x_new[None], p * jnp.eye(1)),
                                    0.0)
        return (x_new, cut_next, values), x_new ** 2

    (_, _, values), costs = jax.lax.scan(body, (jnp.asarray(LQ_X0), jnp.asarray(False),
                                                jnp.asarray(0.0)), jnp.arange(horizon))
    return jnp.sum(costs) + values - jax.lax.stop_gradient(values)


def _lq_truncated_gradient_closed_form(theta, horizon, cuts, p):
    """Σ over windows of d/dθ (Σ_j x_{s+j}² + p x_end²) with x_s constant (cuts: the periods
    after which the state is cut)."""
    phi = LQ_A - LQ_B * theta
    starts = [0] + [c + 1 for c in cuts]
    ends = [c + 1 for c in cuts] + [horizon]
    g = 0.0
    for s, e in zip(starts, ends):
        xs = LQ_X0 * phi ** s
        for j in range(1, e - s + 1):
            g += 2 * (phi ** j * xs) * (-LQ_B * j * phi ** (j - 1) * xs)
        if e < horizon:  # a value at a cut inside the horizon
            j = e - s
            g += p * 2 * (phi ** j * xs) * (-LQ_B * j * phi ** (j - 1) * xs)
    return g


@pytest.mark.parametrize("window,switch_at", [(0, ()), (1, ()), (4, ()), (7, ()), (100, ()),
                                              (0, (5, 11)), (6, (2, 8))])
def test_windowed_gradient_matches_its_closed_form(window, switch_at):
    theta, horizon, p = 0.9, 20, 3.0
    g = jax.grad(_lq_truncated_loss)(jnp.asarray(theta), horizon, window, p, switch_at)
    cuts = sorted({k for k in range(horizon - 1)
                   if (window > 0 and (k + 1) % window == 0) or k in switch_at})
    expected = _lq_truncated_gradient_closed_form(theta, horizon, cuts, p)
    np.testing.assert_allclose(float(g), expected, rtol=1e-10)
    # the value is the plain sum of costs: cuts and values change the gradient only
    phi = LQ_A - LQ_B * theta
    np.testing.assert_allclose(float(_lq_truncated_loss(theta, horizon, window, p, switch_at)),
                               sum((phi ** k * LQ_X0) ** 2 for k in range(1, horizon + 1)),
                               rtol=1e-10)


def test_no_cut_is_the_full_pathwise_gradient_and_a_cut_changes_it():
    theta, horizon = 0.3, 20  # φ = 0.87: a slow closed loop, whose long paths matter
    full = jax.grad(lambda t: jnp.sum((((LQ_A - LQ_B * t) ** jnp.arange(1, horizon + 1))
                                       * LQ_X0) ** 2))(jnp.asarray(theta))
    np.testing.assert_allclose(float(jax.grad(_lq_truncated_loss)(theta, horizon, 0, 3.0)),
                               float(full), rtol=1e-10)
    assert abs(float(jax.grad(_lq_truncated_loss)(theta, horizon, 5, 0.0)) - float(full)) \
        > 0.1 * abs(float(full))


def test_the_exact_cost_to_go_as_value_recovers_the_full_gradient():
    # one cut after period c; the remaining cost from the cut state x is R(θ, x) = S(θ) x² with
    # S = Σ_{j=1}^{H-c-1} φ^{2j}. The windowed estimator with p = S(θ) gets ∂R/∂x dx/dθ from the
    # value and ∂R/∂θ from the second window (its start a constant): their sum is dR/dθ, so it
    # equals the full pathwise gradient; a wrong value (p = S/2, p = 0) does not
    theta, horizon, c = 0.3, 12, 5
    phi = LQ_A - LQ_B * theta
    s_val = sum(phi ** (2 * j) for j in range(1, horizon - c))

    def full_loss(t):
        return jnp.sum((((LQ_A - LQ_B * t) ** jnp.arange(1, horizon + 1)) * LQ_X0) ** 2)

    full = float(jax.grad(full_loss)(jnp.asarray(theta)))
    g_w = float(jax.grad(_lq_truncated_loss)(theta, horizon, 0, s_val, (c,)))
    np.testing.assert_allclose(g_w, full, rtol=1e-9)
    for p in (0.5 * s_val, 0.0):
        g_bad = float(jax.grad(_lq_truncated_loss)(theta, horizon, 0, p, (c,)))
        assert abs(g_bad - full) > 0.01 * abs(full)  # against the 1e-9 agreement above
