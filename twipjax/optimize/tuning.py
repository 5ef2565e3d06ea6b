"""Gradient tuning of the gains, η* and α through the smooth relaxation (pure functions).

Parameters (:class:`Unconstrained`) are mapped so that every constraint holds by construction:
``gains = −exp(z)`` (all four < 0), ``η* = exp(w)`` (> 0) and ``α = exp(−softplus(b))`` (in
(0, 1], reaching 1 as b → −∞). No clipping is ever applied after an update. The yaw gains are not
tuned: the training plant is the longitudinal model, which has no yaw.

Loss (:func:`batch_loss`), the mean over a batch of sampled examples (the Monte-Carlo
distributions of :mod:`twipjax.optimize.monte_carlo`) of per-period averages over the horizon::

    w_pitch θ² + w_track (V − V_ref)² + w_slip s̄² + w_effort (τ/τ_max)² + w_fall softplus((|θ| − θ_0)/δ)²

with s̄ the mean wheel slip (m/s), τ the total torque and the fall barrier θ_0 = 40°, δ = 2°,
which grows steeply as |θ| approaches the 50° cut-off; a fall freezes the plant at > 50°, so a
fallen example keeps paying the barrier for the rest of the horizon. Default weights
(:class:`LossWeights`) make the terms comparable for a good controller: 1/rad², 1 s²/m²,
1 s²/m², 0.01 and 0.1.

It is computed on the smooth model: the limiter at temperature ``T`` (annealed by the caller) and
the stick/slip friction at ``friction_temperature``. Long unstable rollouts explode gradients;
twipjax uses a **horizon curriculum by masking**: the loss only counts periods ``k < horizon``
(``horizon`` grows during training), so no cotangent flows back from beyond it, while the compiled
rollout length stays fixed (one compile).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from twipjax import sim
from twipjax.control.controller import ControllerParams, Reference
from twipjax.dynamics import longitudinal
from twipjax.dynamics.friction import ContactSmoothing
from twipjax.dynamics.params import RobotParams
from twipjax.optimize import monte_carlo as mc

FALL_BARRIER_DEG = 40.0
FALL_BARRIER_WIDTH_DEG = 2.0


class Unconstrained(NamedTuple):
    """What the optimiser updates (all unconstrained reals)."""

    log_neg_gains: Any  # (4,) z, gains = −exp(z)
    log_eta: Any  # () w, η* = exp(w)
    alpha_raw: Any  # () b, α = exp(−softplus(b))


class LossWeights(NamedTuple):
    pitch: float = 1.0
    tracking: float = 1.0
    slip: float = 1.0
    effort: float = 0.01
    fall: float = 0.1


def to_controller(u: Unconstrained, base: ControllerParams) -> ControllerParams:
    """The controller for these unconstrained parameters (the rest from ``base``)."""
    return base._replace(gains=-jnp.exp(u.log_neg_gains), eta_threshold=jnp.exp(u.log_eta),
                         alpha=jnp.exp(-jax.nn.softplus(u.alpha_raw)))


def from_controller(params: ControllerParams, alpha_cap: float = 0.99) -> Unconstrained:
    """Inverse of :func:`to_controller`. α = 1 enters as ``alpha_cap`` = 0.99: the map's slope
    vanishes as α -> 1, so a start at 1 - 1e-4 would barely move."""
    alpha = min(float(params.alpha), alpha_cap)
    sp = -np.log(alpha)  # softplus(b) = −log α
    return Unconstrained(
        log_neg_gains=jnp.log(-jnp.asarray(params.gains, dtype=float)),
        log_eta=jnp.log(jnp.asarray(params.eta_threshold, dtype=float)),
        alpha_raw=jnp.asarray(np.log(np.expm1(sp)), dtype=float),
    )


def example_loss(index, u: Unconstrained, base: ControllerParams, seed, dist: mc.Distributions,
                 nominal: RobotParams, steps: int, horizon, temperature, friction_temperature,
                 weights: LossWeights = LossWeights(), scenario: str = "random"):
    """Loss of one sampled example (see the module docstring); ``index`` picks the sample."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), index)
    k_params, k_sensors, k_noise = jax.random.split(key, 3)
    p = mc.sample_params(k_params, dist, scenario)
    robot = mc.perturbed_robot(p, nominal)
    ctrl = to_controller(u, base)._replace(temperature=temperature)
    init = longitudinal.rolling_state(robot, pitch=p.initial_pitch, v=p.v_initial)

    def reference(t):
        return Reference(jnp.where(t < p.t_step, p.v_start, p.v_end), jnp.zeros_like(t))

    theta0 = jnp.radians(FALL_BARRIER_DEG)
    width = jnp.radians(FALL_BARRIER_WIDTH_DEG)

    def reduce(acc, row, k, was_stopped, bad):
        on = (k < horizon).astype(acc.dtype)
        slip = jnp.mean(row.slip)
        barrier = jax.nn.softplus((jnp.abs(row.pitch) - theta0) / width) ** 2
        term = (weights.pitch * row.pitch**2 + weights.tracking * (row.v - row.v_ref) ** 2
                + weights.slip * slip**2
                + weights.effort * (row.info.tau / (2 * nominal.torque_max)) ** 2
                + weights.fall * barrier)
        return acc + on * term

    total = sim.simulate_reduce(
        "longitudinal", init, reference, steps, robot, mc.sample_surface(p), ctrl, reduce,
        jnp.zeros(()), mc.sample_sensors(p, k_sensors), k_noise,
        ContactSmoothing(friction=friction_temperature))
    return total / jnp.maximum(jnp.minimum(horizon, steps), 1)


def batch_loss(u, indices, base, seed, dist, nominal, steps, horizon, temperature,
               friction_temperature, weights=LossWeights(), scenario="random"):
    """Mean :func:`example_loss` over an index batch (vmapped)."""
    losses = jax.vmap(lambda i: example_loss(i, u, base, seed, dist, nominal, steps, horizon,
                                             temperature, friction_temperature, weights,
                                             scenario))(indices)
    return jnp.mean(losses)


def flatten(u: Unconstrained) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(x, dtype=float)) for x in u])


def unflatten(v) -> Unconstrained:
    v = jnp.asarray(v)
    return Unconstrained(v[:4], v[4], v[5])


def safe_update(optimizer, loss, grads, opt_state, params):
    """One optax update, or none at all if the loss or any gradient is not finite.

    Returns ``(params, opt_state, skipped)``; a skipped step leaves parameters and optimiser
    state exactly as they were (they are never corrupted by a NaN).
    """
    finite = bool(jnp.isfinite(loss)) and all(bool(jnp.all(jnp.isfinite(g)))
                                              for g in jax.tree.leaves(grads))
    if not finite:
        return params, opt_state, True
    updates, opt_state = optimizer.update(grads, opt_state, params)
    import optax

    return optax.apply_updates(params, updates), opt_state, False
