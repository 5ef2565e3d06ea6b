"""Gradient tuning of the gains, η* and α through the smooth relaxation (pure functions).

Parameters (:class:`Unconstrained`) are mapped so that every constraint holds by construction:
``gains = −exp(z)`` (all four < 0), ``η* = exp(w)`` (> 0) and ``α = exp(−softplus(b))`` (in
(0, 1], reaching 1 as b → −∞); for the switch variants (:class:`~twipjax.control.controller.
SwitchingParams`) ``ρ_off = exp(−softplus(b))`` and ``τ_ζ``, ``w``, ``k_μ``, ``k_a`` = ``exp(z)``.
No clipping is ever applied after an update. Which of them are tuned is a static tuple of
:data:`TUNABLE` names (``fields``); the others keep ``base``'s values, and their gradients are
exactly zero. The yaw gains ``(K_Pψ, K_Iψ) = exp(z)`` (both > 0) are tunable on the full plant
(``plant="full"``); the longitudinal model has no yaw, so there their gradient is zero.

Gain schedules (``base.schedule``, :class:`~twipjax.control.schedule.GainSchedule` of S × M
knots): the same map per knot, ``z`` of shape (S, M, 4) and ``w`` of shape (S, M); the knots stay
``base``'s. :func:`flatten` / :func:`unflatten` (with a template) then carry n = 5·S·M + 1 numbers
for :data:`PAPER_FIELDS` (6 at 1×1, 51 at 2×5, 501 at 10×10), the order of
``jax.flatten_util.ravel_pytree`` on the fields' slots in :class:`Unconstrained` order.

Loss (:func:`batch_loss`), the mean over a batch of sampled examples (the Monte-Carlo
distributions of :mod:`twipjax.optimize.monte_carlo`) of per-period averages over the horizon::

    w_pitch θ² + w_track (V − V_ref)² + w_slip s̄² + w_effort (τ/τ_max)² + w_fall softplus((|θ| − θ_0)/δ)²
        + w_chatter ((τ_k − τ_{k−1}) / τ_max)² + w_yaw (ψ̇ − ψ̇_ref)²

with s̄ the mean wheel slip (m/s), τ the total torque (τ_max: both motors' limit, so each ratio
is at most 1), the chattering term the period-to-period torque jump, and the fall barrier
θ_0 = 40°, δ = 2°,
which grows steeply as |θ| approaches the 50° cut-off; a fall freezes the plant at > 50°, so a
fallen example keeps paying the barrier for the rest of the horizon. Default weights
(:class:`LossWeights`) make the terms comparable for a good controller: 1/rad², 1 s²/m²,
1 s²/m², 0.01, 0.1, 0 (the chattering term is off unless asked for) and 1 s²/rad² (zero on
the longitudinal plant, which has no yaw).

It is computed on the smooth model: the limiter at temperature ``T`` (annealed by the caller) and
the stick/slip friction at ``friction_temperature``. Long unstable rollouts explode gradients;
twipjax uses a **horizon curriculum by masking**: the loss only counts periods ``k < horizon``
(``horizon`` grows during training), so no cotangent flows back from beyond it, while the compiled
rollout length stays fixed (one compile).

**Truncated backpropagation** (``truncation``, a :class:`Truncation`; all of it traced, so one
compile serves every window length): the closed loop's state enters period ``k + 1`` through
``stop_gradient`` after every window of K periods and, with ``contact_switch``, after every
period in which a wheel's contact switched between stick and slip
(:mod:`twipjax.optimize.gradient_estimators`). At each cut inside the horizon a terminal value
``V = zᵀ P̄ z`` of ``z = [θ, V − V_ref, θ̇, 0]`` enters the *gradient* only: the loss returned is
``L + (ΣV − stop_gradient(ΣV)) / H``, so its value is the plain loss and its gradient is the
truncated estimator's. ``P̄`` (:func:`value_matrix`) is the LQR cost-to-go of the linearised
model at the nominal robot with ``Q``, ``R`` taken from the loss's weights, divided by the period
so that it is in the loss's per-period units (an analytic critic; the integrator's entry of ``z``
is 0 because the integrator state is the controller's own). The value knows nothing of slip, the
fall barrier or yaw.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from twipjax import sim
from twipjax.control.controller import ControllerParams, Reference
from twipjax.control.interface import Controller
from twipjax.dynamics import full, longitudinal
from twipjax.dynamics.friction import ContactSmoothing
from twipjax.dynamics.params import RobotParams
from twipjax.optimize import gradient_estimators as ge
from twipjax.optimize import monte_carlo as mc

FALL_BARRIER_DEG = 40.0
FALL_BARRIER_WIDTH_DEG = 2.0


class Unconstrained(NamedTuple):
    """What the optimiser updates (all unconstrained reals)."""

    log_neg_gains: Any  # (4,) z, gains = −exp(z); (S, M, 4) for a gain schedule
    log_eta: Any  # () w, η* = exp(w); (S, M) for a gain schedule
    alpha_raw: Any  # () b, α = exp(−softplus(b))
    release_raw: Any = 0.0  # () b, ρ_off = exp(−softplus(b))
    log_indicator_tau: Any = 0.0  # () z, τ_ζ = exp(z) s
    log_blend_width: Any = 0.0  # () z, w = exp(z)
    log_friction_gain: Any = 0.0  # () z, k_μ = exp(z)
    log_demand_gain: Any = 0.0  # () z, k_a = exp(z)
    log_yaw_gains: Any = (0.0, 0.0)  # (2,) z, (K_Pψ, K_Iψ) = exp(z)


TUNABLE = ("gains", "eta_threshold", "alpha", "release_ratio", "indicator_time_constant",
           "blend_width", "friction_gain", "demand_gain", "yaw_gains")
"""Names accepted in ``fields``."""
PAPER_FIELDS = ("gains", "eta_threshold", "alpha")
"""What the default tuning run tunes."""
FULL_FIELDS = PAPER_FIELDS + ("yaw_gains",)
"""What a tuning run on the full plant tunes."""
_SIZES = {"log_neg_gains": 4, "log_yaw_gains": 2}
FLOOR = 1e-4
"""Where a zero-valued positive field enters the exp map (its log would be −inf)."""


class LossWeights(NamedTuple):
    """The weights w of the loss's terms (module docstring's formula), one per term.

    ``pitch`` (1/rad², on θ²), ``tracking`` (s²/m², on (V − V_ref)²), ``slip`` (s²/m², on the
    mean wheel slip squared), ``effort`` (on (τ/τ_max)²), ``fall`` (on the fall barrier),
    ``chatter`` (on the squared period-to-period torque jump over τ_max; 0, off, by default) and
    ``yaw`` (s²/rad², on the yaw-rate error squared; no effect on the longitudinal plant). The
    defaults make the terms comparable for a good controller.
    """

    pitch: float = 1.0
    tracking: float = 1.0
    slip: float = 1.0
    effort: float = 0.01
    fall: float = 0.1
    chatter: float = 0.0
    yaw: float = 1.0


class Truncation(NamedTuple):
    """Where :func:`example_loss` cuts reverse mode and what it adds at a cut (module docstring).
    Every field may be traced."""

    window: Any = 0  # () int, periods K per window; <= 0: no windows
    contact_switch: Any = False  # () bool, also cut where a wheel switches stick <-> slip
    value: Any = None  # (4, 4) P̄ of value_matrix, or None: no terminal value
    slip_tolerance: Any = 1e-3  # () m/s, |slip| above it counts as sliding


def value_matrix(nominal: RobotParams, weights: LossWeights = LossWeights(), dt: float = 1e-3,
                 rate_weight: float = 1e-6, integral_weight: float = 1e-6) -> np.ndarray:
    """(4, 4) ``P̄ = P / dt``: the LQR cost-to-go of :func:`twipjax.dynamics.linear.lqi_design`
    at ``nominal`` with ``Q = diag(w_pitch, w_track, rate_weight, integral_weight)`` and
    ``R = w_effort / (2 τ_max)²`` (the loss's weights; the loss does not weigh θ̇ or the
    integral, so they get ``rate_weight`` and ``integral_weight``, small but positive as the
    Riccati solution needs), per period of ``dt`` s. Host-side (numpy)."""
    from twipjax.dynamics.linear import lqi_design

    if not dt > 0:
        raise ValueError(f"value_matrix: dt must be > 0, got {dt}")
    r = weights.effort / (2.0 * float(nominal.torque_max)) ** 2
    design = lqi_design(nominal, q=(weights.pitch, weights.tracking, rate_weight,
                                    integral_weight), r=r)
    return np.asarray(design.cost_to_go, dtype=float) / dt


def training_distribution(plant: str) -> tuple:
    """``(Distributions, yaw_rate_ref)`` of the tuning runs on ``plant``: the Monte-Carlo
    defaults and no yaw-rate reference on the longitudinal plant; on the full plant, the ice
    under one wheel in :data:`~twipjax.optimize.monte_carlo.FULL_PLANT_ONE_WHEEL_PROB` of the
    examples and a yaw-rate step uniform on
    :data:`~twipjax.optimize.monte_carlo.FULL_PLANT_YAW_RATE_REF` (rad/s)."""
    dist = mc.Distributions()
    if plant == "full":
        return dist._replace(one_wheel_prob=mc.FULL_PLANT_ONE_WHEEL_PROB), \
            mc.FULL_PLANT_YAW_RATE_REF
    return dist, (0.0, 0.0)


def check_fields(fields) -> tuple:
    """``fields`` as a tuple, or ``ValueError`` for an unknown or repeated name."""
    fields = tuple(fields)
    for f in fields:
        if f not in TUNABLE:
            raise ValueError(f"unknown tunable field {f!r}; expected some of {TUNABLE}")
    if len(set(fields)) != len(fields) or not fields:
        raise ValueError(f"fields: need distinct names, at least one, got {fields}")
    return fields


def _unit_ratio(raw):
    return jnp.exp(-jax.nn.softplus(raw))


def _scheduled(u: Unconstrained, base: ControllerParams, fields: tuple) -> ControllerParams:
    """``base`` with its schedule's tables from ``u`` (the shapes are static)."""
    sched = base.schedule
    shape = jnp.shape(sched.eta_threshold)
    updates = {}
    if "gains" in fields:
        if jnp.shape(u.log_neg_gains) != shape + (4,):
            raise ValueError(f"log_neg_gains: shape {jnp.shape(u.log_neg_gains)} does not match "
                             f"the base's {shape[0]}x{shape[1]} gain schedule (expected "
                             f"{shape + (4,)})")
        updates["gains"] = -jnp.exp(u.log_neg_gains)
    if "eta_threshold" in fields:
        if jnp.shape(u.log_eta) != shape:
            raise ValueError(f"log_eta: shape {jnp.shape(u.log_eta)} does not match the base's "
                             f"gain schedule (expected {shape})")
        updates["eta_threshold"] = jnp.exp(u.log_eta)
    return base._replace(schedule=sched._replace(**updates))


def to_controller(u: Unconstrained, base: ControllerParams,
                  fields: tuple = PAPER_FIELDS) -> ControllerParams:
    """The controller for these unconstrained parameters; fields not named keep ``base``'s.

    With a gain schedule in ``base`` the gains and η* go to its tables (module docstring)."""
    if base.schedule is not None:  # a static choice
        base = _scheduled(u, base, fields)
        fields = tuple(f for f in fields if f not in ("gains", "eta_threshold"))
    elif jnp.ndim(u.log_neg_gains) != 1 or jnp.ndim(u.log_eta) != 0:
        raise ValueError("to_controller: scheduled parameters (log_neg_gains of shape "
                         f"{jnp.shape(u.log_neg_gains)}) need a base with a gain schedule")
    values = {
        "gains": lambda: -jnp.exp(u.log_neg_gains),
        "eta_threshold": lambda: jnp.exp(u.log_eta),
        "alpha": lambda: _unit_ratio(u.alpha_raw),
        "yaw_gains": lambda: jnp.exp(jnp.asarray(u.log_yaw_gains)),
    }
    switch = {
        "release_ratio": lambda: _unit_ratio(u.release_raw),
        "indicator_time_constant": lambda: jnp.exp(u.log_indicator_tau),
        "blend_width": lambda: jnp.exp(u.log_blend_width),
        "friction_gain": lambda: jnp.exp(u.log_friction_gain),
        "demand_gain": lambda: jnp.exp(u.log_demand_gain),
    }
    top = {f: values[f]() for f in fields if f in values}
    sw = {f: switch[f]() for f in fields if f in switch}
    return base._replace(**top, switching=base.switching._replace(**sw))


def _ratio_raw(value, cap):
    sp = -np.log(min(float(value), cap))  # softplus(b) = −log ρ
    return jnp.asarray(np.log(np.expm1(sp)), dtype=float)


def _log(value):
    return jnp.log(jnp.maximum(jnp.asarray(value, dtype=float), FLOOR))


def from_controller(params: ControllerParams, alpha_cap: float = 0.99) -> Unconstrained:
    """Inverse of :func:`to_controller`. α = 1 enters as ``alpha_cap`` = 0.99 (ρ_off = 1 too): the
    map's slope vanishes as α -> 1, so a start at 1 - 1e-4 would barely move. Zero-valued positive
    switch fields enter as :data:`FLOOR`. A gain schedule's tables give (S, M, 4) and (S, M)."""
    sw = params.switching
    src = params if params.schedule is None else params.schedule
    return Unconstrained(
        log_neg_gains=jnp.log(-jnp.asarray(src.gains, dtype=float)),
        log_eta=jnp.log(jnp.asarray(src.eta_threshold, dtype=float)),
        alpha_raw=_ratio_raw(params.alpha, alpha_cap),
        release_raw=_ratio_raw(sw.release_ratio, alpha_cap),
        log_indicator_tau=_log(sw.indicator_time_constant),
        log_blend_width=_log(sw.blend_width),
        log_friction_gain=_log(sw.friction_gain),
        log_demand_gain=_log(sw.demand_gain),
        log_yaw_gains=_log(params.yaw_gains),
    )


def total_torque(row) -> Any:
    """() N·m, the total longitudinal torque command of a :class:`~twipjax.sim.Trajectory` row:
    the controller's ``info.tau`` when it reports one (the paper's law: before the motor clip),
    else the sum of its two wheel-torque commands."""
    tau = getattr(row.info, "tau", None)
    return jnp.sum(row.command) if tau is None else tau


def example_loss(index, u, base: ControllerParams | Controller, seed, dist: mc.Distributions,
                 nominal: RobotParams, steps: int, horizon, temperature, friction_temperature,
                 weights: LossWeights = LossWeights(), scenario: str = "random",
                 fields: tuple = PAPER_FIELDS, remat: bool = False, plant: str = "longitudinal",
                 yaw_rate_ref: tuple = (0.0, 0.0), truncation: Truncation | None = None):
    """Loss of one sampled example (see the module docstring); ``index`` picks the sample.

    ``base``: the paper's ``ControllerParams`` (``u`` an :class:`Unconstrained`, the ``fields``
    named are tuned) or any :class:`~twipjax.control.interface.Controller` (``u`` its
    unconstrained parameters: ``params = base.constrain(u, base.params)``; ``fields`` unused),
    run at limiter temperature ``temperature``.
    ``plant`` (static): ``"longitudinal"`` or ``"full"``. ``yaw_rate_ref`` (static ``(low,
    high)`` rad/s): the yaw-rate reference ψ̇_ref, uniform on that range, applies from the
    sample's ``t_step`` on (0 before), with V_ref's step. ``truncation``: the truncated
    estimator's cuts and terminal value (module docstring); None (default): the full pathwise
    gradient."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), index)
    k_params, _, k_noise = jax.random.split(key, 3)  # the same streams as the Monte-Carlo's
    p = mc.sample_params(k_params, dist, scenario)
    robot = mc.perturbed_robot(p, nominal)
    if isinstance(base, Controller):  # any law: its own parameterisation
        ctrl = base.replace(params=base.constrain(u, base.params))
    else:  # the paper's law, the fields of ``fields``
        ctrl = to_controller(u, base, fields)
    if plant == "full":
        init = full.rolling_state(robot, pitch=p.initial_pitch, v=p.v_initial)
    elif plant == "longitudinal":
        init = longitudinal.rolling_state(robot, pitch=p.initial_pitch, v=p.v_initial)
    else:
        raise ValueError(f"plant {plant!r}: tuning runs on 'longitudinal' or 'full'")

    # ψ̇_ref from its own stream (fold_in(key, 21)): every other draw stays the Monte-Carlo's
    yaw_ref = jax.random.uniform(jax.random.fold_in(key, 21), (), minval=yaw_rate_ref[0],
                                 maxval=yaw_rate_ref[1])

    def reference(t):
        after = t >= p.t_step
        return Reference(jnp.where(after, p.v_end, p.v_start), jnp.where(after, yaw_ref, 0.0 * t))

    theta0 = jnp.radians(FALL_BARRIER_DEG)
    width = jnp.radians(FALL_BARRIER_WIDTH_DEG)

    def reduce(acc, row, k, was_stopped, bad):
        total, tau_prev = acc[:2]
        tau = total_torque(row)
        on = (k < horizon).astype(total.dtype)
        slip = jnp.mean(row.slip)
        barrier = jax.nn.softplus((jnp.abs(row.pitch) - theta0) / width) ** 2
        scale = 2 * nominal.torque_max
        term = (weights.pitch * row.pitch**2 + weights.tracking * (row.v - row.v_ref) ** 2
                + weights.slip * slip**2
                + weights.effort * (tau / scale) ** 2
                + weights.fall * barrier
                + weights.chatter * ((tau - tau_prev) / scale) ** 2
                + weights.yaw * (row.yaw_rate - row.yaw_rate_ref) ** 2)
        if truncation is None:
            return total + on * term, tau
        _, _, mode_prev, _, values = acc
        mode = ge.contact_mode(row.slip, truncation.slip_tolerance)
        switched = ge.contact_switched(mode_prev, mode) & jnp.asarray(truncation.contact_switch)
        cut = (ge.window_end(k, truncation.window) | switched) & (k + 1 < horizon)
        if truncation.value is not None:
            z = jnp.stack([row.pitch, row.v - row.v_ref, row.pitch_rate, jnp.zeros_like(row.v)])
            values = values + jnp.where(cut, ge.quadratic_value(z, truncation.value), 0.0)
        return total + on * term, tau, mode, cut, values

    zero = jnp.zeros(())
    acc0 = (zero, zero)
    if truncation is not None:
        acc0 = (zero, zero, jnp.zeros(2, bool), jnp.zeros((), bool), zero)
    acc = sim.simulate_reduce(
        plant, init, reference, steps, robot, mc.sample_surface(p), ctrl, reduce, acc0,
        mc.sample_sensors(p), k_noise, ContactSmoothing(friction=friction_temperature),
        remat=remat, temperature=temperature,
        gradient_cut=None if truncation is None else (lambda a: a[3]))
    total = acc[0]
    if truncation is not None:  # the value's gradient only; the loss's value is unchanged
        total = total + (acc[4] - jax.lax.stop_gradient(acc[4]))
    return total / jnp.maximum(jnp.minimum(horizon, steps), 1)


def batch_loss(u, indices, base, seed, dist, nominal, steps, horizon, temperature,
               friction_temperature, weights=LossWeights(), scenario="random",
               fields=PAPER_FIELDS, remat=False, plant="longitudinal", yaw_rate_ref=(0.0, 0.0),
               truncation=None):
    """Mean :func:`example_loss` over an index batch (vmapped); ``remat``: see
    :func:`twipjax.sim.simulate_reduce`."""
    losses = jax.vmap(lambda i: example_loss(i, u, base, seed, dist, nominal, steps, horizon,
                                             temperature, friction_temperature, weights,
                                             scenario, fields, remat, plant,
                                             yaw_rate_ref, truncation))(indices)
    return jnp.mean(losses)


def batch_value_and_grad(u, indices, base, seed, dist, nominal, steps, horizon, temperature,
                         friction_temperature, weights=LossWeights(), scenario="random",
                         fields=PAPER_FIELDS, remat=False, plant="longitudinal",
                         yaw_rate_ref=(0.0, 0.0), truncation=None):
    """``(loss, grads, dropped)``: the mean loss and gradient over the examples of the batch
    whose own loss and gradient are finite, and how many were dropped. ``truncation``: see
    :func:`example_loss` (the gradient is then the truncated estimator's).

    Reverse mode through a 6 s closed loop in float32 occasionally overflows for one example (the
    estimators difference the plant state twice per period, so backward cotangents reach ~1e14
    even in healthy examples, and a rare one overflows to inf; measured with the gyro law: one
    example in ~100 of the default run). Averaging the others keeps the step, where the batch
    mean would be NaN and the whole update lost. All examples dropped: NaN (``safe_update`` skips).
    """
    def one(i):
        return jax.value_and_grad(lambda v: example_loss(i, v, base, seed, dist, nominal, steps,
                                                         horizon, temperature,
                                                         friction_temperature, weights, scenario,
                                                         fields, remat, plant,
                                                         yaw_rate_ref, truncation))(u)

    losses, grads = jax.vmap(one)(indices)
    ok = jnp.isfinite(losses)
    for g in jax.tree.leaves(grads):
        ok = ok & jnp.all(jnp.isfinite(g.reshape(g.shape[0], -1)), axis=1)
    n = jnp.sum(ok)
    safe_n = jnp.maximum(n, 1)

    def mean(x):
        mask = ok.reshape((-1,) + (1,) * (x.ndim - 1))
        return jnp.where(n > 0, jnp.sum(jnp.where(mask, x, 0.0), axis=0) / safe_n, jnp.nan)

    return mean(losses), jax.tree.map(mean, grads), indices.shape[0] - n


SLOTS = dict(zip(TUNABLE, Unconstrained._fields))
"""The :class:`Unconstrained` slot of each tunable field."""


def _slots(fields):
    return Unconstrained._fields if fields is None else [SLOTS[f] for f in TUNABLE if f in fields]


def flatten(u: Unconstrained, fields: tuple | None = None) -> np.ndarray:
    """The slots of ``fields`` (default: all) as one vector, in :class:`Unconstrained` order (the
    order of ``ravel_pytree`` on those slots; each slot in row-major order)."""
    return np.concatenate([np.ravel(np.asarray(getattr(u, n), dtype=float))
                           for n in _slots(fields)])


def unflatten(v, fields: tuple | None = None, template: Unconstrained | None = None
              ) -> Unconstrained:
    """Inverse of :func:`flatten`; slots not in ``fields`` come from ``template`` (default 0).

    Slot shapes are ``template``'s (a gain schedule's (S, M, 4) and (S, M)), else the constant
    law's. Traceable (jit/vmap over ``v``)."""
    v = jnp.asarray(v)
    names = _slots(fields)
    out = {n: jnp.zeros(_SIZES.get(n, ())) for n in Unconstrained._fields}
    if template is not None:
        out.update(template._asdict())
    _, unravel = ravel_pytree(tuple(jnp.zeros(jnp.shape(out[n])) for n in names))
    i = sum(int(np.prod(jnp.shape(out[n]), dtype=int)) for n in names)
    if v.shape != (i,):
        raise ValueError(f"unflatten: expected {i} values for {names}, got shape {v.shape}")
    out.update(zip(names, unravel(v)))
    return Unconstrained(**out)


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
