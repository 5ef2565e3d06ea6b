"""Gradient estimators for tuning through a non-smooth closed loop (pure functions, no I/O).

Notation: ``x`` (n,) is the flat unconstrained parameter vector (a :mod:`twipjax.optimize.tuning`
parameterisation raveled by ``jax.flatten_util.ravel_pytree``); ``F`` is the exact loss (the
switching law at temperature 0, piecewise smooth with jumps where a rollout's switch sequence
changes); ``F_T`` the smooth loss (the relaxation, differentiable); σ the smoothing scale, in the
units of ``x``; ε ~ N(0, I_n). Every estimator targets the gradient of the Gaussian smoothing
``F_σ(x) = E_ε F(x + σε)`` (σ = 0: the plain pathwise gradient of ``F_T``):

* **zeroth order** (antithetic randomized smoothing, Nesterov & Spokoiny 2017): for M pairs,
  ``ĝ₀ = 1/M Σ_j (F(x + σε_j) − F(x − σε_j)) ε_j / (2σ)``, N = 2M rollouts of ``F``, unbiased for
  ∇F_σ whatever the jumps of ``F``;
* **first order** (pathwise at perturbed points): ``ĝ₁ = 1/N Σ_i ∇F_T(x + σε_i)``, biased where
  ``F_T`` misses a jump of ``F`` (the pathwise gradient sees the relaxation, not the jump);
* **α-order** (Suh, Simchowitz, Zhang & Tedrake, ICML 2022, "Do differentiable simulators give
  better policy gradients?"): ``ĝ_α = α ĝ₁ + (1 − α) ĝ₀`` with α the solution of
  ``min α² v₁ + (1 − α)² v₀  s.t.  ε + α ‖ĝ₁ − ĝ₀‖ ≤ γ`` (v₀, v₁: the empirical variances of the
  two batch means, trace of the covariance over the sample count; ε = z √v₀ a confidence bound on
  ‖ĝ₀ − ∇F_σ‖): α = v₀ / (v₀ + v₁) where that meets the bound, else ``(γ − ε) / ‖ĝ₁ − ĝ₀‖``,
  clipped to [0, 1]. twipjax gives γ as a multiple of ε (``gamma_ratio``, γ = c ε): the first-order
  estimate is trusted as far as its distance from the unbiased zeroth-order one is explained by
  the latter's own sampling error, which makes the rule free of the loss's scale.

**Rollout accounting** (:class:`RolloutCount`, :func:`env_steps`): a rollout is one parameter
vector simulated over the caller's example batch. A forward rollout of H periods costs H
env-steps; a gradient (value and reverse-mode gradient) costs one forward plus one backward
pass, counted as 2H. α-order evaluates both estimators at the same N points: N forward and N
gradient rollouts.

* **inverse-variance weighting**: ``ĝ_iv = α ĝ₁ + (1 − α) ĝ₀`` with ``α = v₀ / (v₀ + v₁)``
  every step, the minimum-variance combination of two unbiased estimates, without α-order's bias
  bound (it trusts the first-order estimate as far as its variance alone says).

The estimators take the losses or gradients already evaluated at the points they ask for
(:func:`smoothing_points`); the caller owns the evaluation (and applies ``jit``/``vmap``), and
:func:`estimate` is the one loop that ties them together.

**Truncated backpropagation through a rollout** (Xu et al., ICLR 2022, SHAC; Georgiev et al.,
ICML 2024, AHAC). A rollout of H periods with state ``s_k`` and per-period cost ``c_k``; the
pathwise gradient of ``Σ_k c_k`` multiplies H state Jacobians, which through stick–slip contact
explodes or is dominated by the relaxation's stiff transitions. The primitives here cut it:

* :func:`stop_gradient_where` stops the gradient of the whole state where a cut is traced true
  (forward values unchanged), the one primitive :func:`twipjax.sim.simulate_reduce` applies at the
  start of a period (its ``gradient_cut``);
* **windows** (:func:`window_end`): a cut after every K periods, and a terminal value
  :func:`quadratic_value` ``V(z) = zᵀ P z`` added at each window end so that the cost beyond the
  cut still pulls on the window's parameters (the estimator is the gradient of
  ``Σ_k c_k + Σ_cuts V(z_cut)``, each window's state entering as a constant);
* **adaptive truncation** (:func:`contact_mode`, :func:`contact_switched`): a cut (with the same
  value) wherever a wheel's contact switches between stick (``|slip| ≤ tolerance``) and slip;
* **annealing** (:func:`anneal`): the relaxation's temperatures go geometrically toward exact over
  training.

:func:`twipjax.optimize.tuning.example_loss` (its ``truncation``) assembles them on the closed
loop, with ``P`` from the linearised model's LQR Riccati solution (an analytic critic:
:func:`twipjax.optimize.tuning.value_matrix`).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from twipjax.sim import stop_gradient_where  # noqa: F401  (re-exported: the one cut primitive)

KINDS = ("pathwise", "zeroth_order", "first_order", "alpha_order", "inverse_variance")
"""Estimator names accepted by :func:`estimate`."""


class RolloutCount(NamedTuple):
    """Rollouts spent by one estimate."""

    forward: int = 0  # rollouts of the (exact) loss alone
    gradient: int = 0  # rollouts with a value and reverse-mode gradient (smooth loss)


def env_steps(count: RolloutCount, periods: int, batch: int = 1) -> int:
    """Env-steps of ``count`` rollouts of ``batch`` examples over ``periods`` periods each: a
    forward pass costs ``periods``, a gradient one forward plus one backward pass, ``2 periods``."""
    if periods < 0 or batch < 0:
        raise ValueError(f"env_steps: periods and batch must be >= 0, got {periods}, {batch}")
    return int(batch) * int(periods) * (int(count.forward) + 2 * int(count.gradient))


class AlphaInfo(NamedTuple):
    """What the α-order rule saw (logged every step)."""

    alpha: Any  # () the blend weight of the first-order estimate, in [0, 1]
    var_zeroth: Any  # () v₀, trace of the zeroth-order batch mean's covariance
    var_first: Any  # () v₁, the same for the first-order batch mean
    confidence: Any  # () ε = z √v₀
    gap: Any  # () ‖ĝ₁ − ĝ₀‖


def smoothing_points(key, x, sigma, n_samples: int):
    """``(points (N, n), eps (N, n))``: antithetic ``x ± σ ε_j``; rows ``j`` and ``j + N/2`` are a
    pair (the caller evaluates a pair on the same examples). ``n_samples`` must be even."""
    if n_samples < 2 or n_samples % 2:
        raise ValueError(f"smoothing_points: n_samples must be even and >= 2, got {n_samples}")
    if not float(sigma) > 0:
        raise ValueError(f"smoothing_points: sigma must be > 0, got {sigma}")
    half = jax.random.normal(key, (n_samples // 2,) + jnp.shape(x), dtype=jnp.result_type(x))
    eps = jnp.concatenate([half, -half])
    return x + sigma * eps, eps


def zeroth_order(values, eps, sigma):
    """``(ĝ₀ (n,), per-pair estimates (M, n))`` from the losses at :func:`smoothing_points`."""
    m = eps.shape[0] // 2
    per_pair = ((values[:m] - values[m:]) / (2 * sigma))[:, None] * eps[:m]
    return jnp.mean(per_pair, axis=0), per_pair


def first_order(grads):
    """``(ĝ₁ (n,), per-sample gradients (N, n))``: the mean of the pathwise gradients."""
    return jnp.mean(grads, axis=0), grads


def _mean_variance(samples):
    """Trace of the covariance of the sample mean (unbiased, over ``len(samples)``)."""
    k = samples.shape[0]
    return jnp.sum(jnp.var(samples, axis=0, ddof=1)) / k


def alpha_blend(zeroth_samples, first_samples, gamma_ratio: float = 2.0, z: float = 1.96):
    """``(ĝ_α (n,), AlphaInfo)``: Suh et al.'s α-order blend (module docstring) of the per-pair
    zeroth-order and the per-sample first-order estimates."""
    g0 = jnp.mean(zeroth_samples, axis=0)
    g1 = jnp.mean(first_samples, axis=0)
    v0 = _mean_variance(zeroth_samples)
    v1 = _mean_variance(first_samples)
    eps = z * jnp.sqrt(v0)
    gamma = gamma_ratio * eps
    gap = jnp.linalg.norm(g1 - g0)
    a_var = v0 / jnp.maximum(v0 + v1, jnp.finfo(jnp.result_type(v0)).tiny)
    a_bound = (gamma - eps) / jnp.maximum(gap, jnp.finfo(jnp.result_type(gap)).tiny)
    alpha = jnp.clip(jnp.where(eps + a_var * gap <= gamma, a_var, a_bound), 0.0, 1.0)
    return alpha * g1 + (1 - alpha) * g0, AlphaInfo(alpha, v0, v1, eps, gap)


def inverse_variance_blend(zeroth_samples, first_samples):
    """``(ĝ_iv (n,), AlphaInfo)``: the per-step inverse-variance blend (module docstring),
    ``α = v₀ / (v₀ + v₁)``, of the per-pair zeroth-order and per-sample first-order estimates.
    ``AlphaInfo.confidence`` is α-order's ε = 1.96 √v₀, for the log only."""
    g0 = jnp.mean(zeroth_samples, axis=0)
    g1 = jnp.mean(first_samples, axis=0)
    v0 = _mean_variance(zeroth_samples)
    v1 = _mean_variance(first_samples)
    alpha = v0 / jnp.maximum(v0 + v1, jnp.finfo(jnp.result_type(v0)).tiny)
    return alpha * g1 + (1 - alpha) * g0, AlphaInfo(alpha, v0, v1, 1.96 * jnp.sqrt(v0),
                                                    jnp.linalg.norm(g1 - g0))


def window_end(k, window):
    """() bool: period ``k`` (0-based) is the last of a window of ``window`` periods,
    ``(k + 1) % window == 0``; ``window <= 0`` (traced or not): never (no windows)."""
    window = jnp.asarray(window)
    return (window > 0) & ((jnp.asarray(k) + 1) % jnp.maximum(window, 1) == 0)


def contact_mode(slip, tolerance):
    """Bool array of ``slip``'s shape: each contact slides (``|slip| > tolerance``, m/s) rather
    than sticks. ``slip``: the wheels' slip velocities (m/s), e.g. ``Trajectory.slip``."""
    return jnp.abs(slip) > tolerance


def contact_switched(previous_mode, mode):
    """() bool: some contact changed between stick and slip from one period to the next."""
    return jnp.any(jnp.asarray(previous_mode) != jnp.asarray(mode))


def quadratic_value(z, p):
    """() the terminal value ``zᵀ P z`` of state deviation ``z`` (n,) under ``P`` (n, n)."""
    z = jnp.asarray(z)
    return z @ (jnp.asarray(p) @ z)


def anneal(fraction, start, end):
    """The temperature at ``fraction`` ∈ [0, 1] of training (clipped): geometric from ``start``
    to ``end``, ``start (end / start)^fraction``; both must be > 0 (host-side check)."""
    if not (float(start) > 0 and float(end) > 0):
        raise ValueError(f"anneal: start and end must be > 0, got {start}, {end}")
    f = min(max(float(fraction), 0.0), 1.0)
    return float(start) * (float(end) / float(start)) ** f


def estimate(kind: str, key, x, sigma, n_samples: int, forward: Callable, gradient: Callable,
             gamma_ratio: float = 2.0):
    """``(loss, ĝ (n,), RolloutCount, AlphaInfo | None)`` of estimator ``kind`` (:data:`KINDS`).

    ``forward(points (N, n)) -> (N,)`` exact losses and ``gradient(points (N, n)) -> ((N,),
    (N, n))`` smooth losses and gradients are the caller's (row i of the points is sample i; the
    caller decides its examples, a pair of antithetic rows sharing theirs). ``pathwise``: the
    gradient at ``x`` itself, ``n_samples`` rows (σ unused); ``zeroth_order``: ``n_samples`` exact
    rollouts; ``first_order``: ``n_samples`` gradients at the smoothing points; ``alpha_order``
    and ``inverse_variance``: both at the same points. ``loss`` is the mean of the losses
    evaluated (exact where there are any)."""
    if kind not in KINDS:
        raise ValueError(f"estimator {kind!r}: expected one of {KINDS}")
    blended = kind in ("alpha_order", "inverse_variance")
    if n_samples < (4 if blended else 1):
        raise ValueError(f"estimator {kind!r}: n_samples must be >= 1 (>= 4 for the blends: "
                         f"the zeroth-order variance needs two pairs), got {n_samples}")
    if kind == "pathwise":
        losses, grads = gradient(jnp.broadcast_to(x, (n_samples,) + jnp.shape(x)))
        return jnp.mean(losses), jnp.mean(grads, axis=0), RolloutCount(gradient=n_samples), None
    points, eps = smoothing_points(key, x, sigma, n_samples)
    if kind == "zeroth_order":
        values = forward(points)
        g, _ = zeroth_order(values, eps, sigma)
        return jnp.mean(values), g, RolloutCount(forward=n_samples), None
    if kind == "first_order":
        losses, grads = gradient(points)
        return jnp.mean(losses), jnp.mean(grads, axis=0), RolloutCount(gradient=n_samples), None
    values = forward(points)
    _, grads = gradient(points)
    _, per_pair = zeroth_order(values, eps, sigma)
    if kind == "inverse_variance":
        g, info = inverse_variance_blend(per_pair, grads)
    else:
        g, info = alpha_blend(per_pair, grads, gamma_ratio)
    return jnp.mean(values), g, RolloutCount(forward=n_samples, gradient=n_samples), info
