"""A worked user controller: the paper's law plus a small learned residual (an MLP).

The residual adds a torque to the paper's total longitudinal torque, before the split between the
wheels and the motor clip::

    f      = (s − centre) ⊙ scale                                    (F,) normalised features
    Δτ     = σ_τ (W₂ tanh(W₁ f + b₁) + b₂)                           N·m
    τ'     = τ + Δτ,   τ_L,R = clip(τ'/2 ∓ u_yaw/2, ±τ_max)

with τ, u_yaw and the signals s of one period of the paper's law (:func:`~twipjax.control.
controller.controller_step`, any mode or variant), in this order (:data:`FEATURES`):

====================  =====================================================  ===========
feature               signal                                                 unit
====================  =====================================================  ===========
``pitch``             θ, the measured attitude pitch                          rad
``pitch_rate``        θ̇, the gyro                                            rad/s
``velocity_error``    V_ref − r ω̄                                            m/s
``velocity_integral`` ∫(V_ref − r ω̄) dt                                      m
``indicator``         ζ, the slip indicator the switch compares with η*      1
``limiter``           the limiter's gate in [0, 1]                            1
``tau_max``           τ̂_max of eq. (12)                                      N·m
``tau``               τ, the paper law's total torque                         N·m
====================  =====================================================  ===========

``W₂`` and ``b₂`` start at zero, so the law starts as the paper's: bit for bit through
:func:`twipjax.sim.simulate` (tested in float64; it held in float32 on the acceleration
scenario too). In a float32 program that XLA fuses
differently (the Monte-Carlo's vmapped groups) the two can differ in the last bit, which the
chaotic stick–slip closed loop amplifies: measured on 256 random Monte-Carlo surfaces, 1 fall
outcome of 256 flips. ``W₁`` and ``b₁``
start at a seeded random draw (Glorot-uniform, zero bias) so that the residual's gradient is not
identically zero. Tuning (:mod:`twipjax.optimize.tuning`) moves the MLP's weights only; the paper
part stays at its parameters. ``H`` hidden units give ``(F + 2) H + 1`` tuned numbers (321 at the
default H = 32).

The limiter's temperature reaches the paper part; the MLP itself is smooth.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from twipjax.control.controller import (
    ControllerParams,
    init_state,
    paper_controller,
    paper_step,
    params_from_frozen,
    validate_controller,
)
from twipjax.control.defaults import RESIDUAL_FEATURES
from twipjax.control.interface import Controller, Reference
from twipjax.dynamics.sensors import Measurement

FEATURES = RESIDUAL_FEATURES
"""The residual's input features, in order (module docstring)."""

FEATURE_SCALE = (10.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.1, 0.1)
"""Per-feature scales of the default normalisation (1 / typical magnitude)."""

DEFAULT_HIDDEN = 32
DEFAULT_OUTPUT_SCALE = 1.0  # N·m


class MLPParams(NamedTuple):
    """The residual MLP (module docstring)."""

    w1: Any  # (H, F)
    b1: Any  # (H,)
    w2: Any  # (H,)
    b2: Any  # ()


class ResidualParams(NamedTuple):
    """The paper's law (``base``) and its residual."""

    base: ControllerParams
    mlp: MLPParams
    feature_centre: Any  # (F,) in the features' units
    feature_scale: Any  # (F,) 1 / unit
    output_scale: Any  # () N·m, σ_τ


class ResidualInfo(NamedTuple):
    """Per-period signals: the paper law's, the residual and the resulting total torque."""

    paper: Any  # twipjax.control.controller.ControllerInfo
    features: Any  # (F,) normalised
    residual: Any  # () N·m, Δτ
    tau: Any  # () N·m, τ + Δτ, before the motor clip


def init_mlp(key, n_features: int = len(FEATURES), hidden: int = DEFAULT_HIDDEN) -> MLPParams:
    """Glorot-uniform W₁, zero b₁, and a zero output layer (the residual starts at 0)."""
    limit = np.sqrt(6.0 / (n_features + hidden))
    w1 = jax.random.uniform(key, (hidden, n_features), minval=-limit, maxval=limit)
    return MLPParams(w1=np.asarray(w1, dtype=float), b1=np.zeros(hidden), w2=np.zeros(hidden),
                     b2=np.zeros(()))


def residual_params(base: ControllerParams | None = None, hidden: int = DEFAULT_HIDDEN,
                    seed: int = 0) -> ResidualParams:
    """The default residual over ``base`` (default: the paper's proposed law)."""
    if isinstance(hidden, bool) or not isinstance(hidden, (int, np.integer)) or hidden < 1:
        raise ValueError(f"residual: hidden must be a positive integer, got {hidden!r}")
    base = paper_controller("proposed") if base is None else base
    return validate_residual(ResidualParams(
        base=base, mlp=init_mlp(jax.random.PRNGKey(seed), len(FEATURES), int(hidden)),
        feature_centre=np.zeros(len(FEATURES)), feature_scale=np.array(FEATURE_SCALE),
        output_scale=DEFAULT_OUTPUT_SCALE))


def validate_residual(params: ResidualParams) -> ResidualParams:
    """Check concrete :class:`ResidualParams`; ``ValueError`` names the field."""
    if not isinstance(params, ResidualParams):
        raise ValueError(f"expected ResidualParams, got {type(params).__name__}")
    base = validate_controller(params.base)
    f = len(FEATURES)

    def array(name, raw, shape):
        a = np.asarray(raw, dtype=float)
        if a.shape != shape:
            raise ValueError(f"residual field {name!r}: expected shape {shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"residual field {name!r}: must be finite")
        return a

    hidden = np.shape(params.mlp.b1)[0] if np.ndim(params.mlp.b1) == 1 else -1
    if hidden < 1:
        raise ValueError(f"residual field 'mlp.b1': expected shape (H,), got "
                         f"{np.shape(params.mlp.b1)}")
    mlp = MLPParams(w1=array("mlp.w1", params.mlp.w1, (hidden, f)),
                    b1=array("mlp.b1", params.mlp.b1, (hidden,)),
                    w2=array("mlp.w2", params.mlp.w2, (hidden,)),
                    b2=array("mlp.b2", params.mlp.b2, ()))
    scale = array("output_scale", params.output_scale, ())
    if scale <= 0:
        raise ValueError(f"residual field 'output_scale': must be > 0, got {float(scale)}")
    return ResidualParams(base=base, mlp=mlp,
                          feature_centre=array("feature_centre", params.feature_centre, (f,)),
                          feature_scale=array("feature_scale", params.feature_scale, (f,)),
                          output_scale=float(scale))


def residual_features(measurement: Measurement, reference: Reference, info, state_after) -> Any:
    """(F,) raw features (module docstring) from one period of the paper's law."""
    return jnp.stack([measurement.pitch, measurement.pitch_rate,
                      reference.v_ref - info.v_wheel, state_after.vel_integral,
                      info.indicator, info.limiter, info.tau_max, info.tau])


def mlp_output(mlp: MLPParams, features):
    """``W₂ tanh(W₁ f + b₁) + b₂`` for normalised features ``f`` (F,)."""
    return jnp.dot(mlp.w2, jnp.tanh(mlp.w1 @ features + mlp.b1)) + mlp.b2


def residual_init(measurement: Measurement, params: ResidualParams, wheel_rate=(0.0, 0.0)):
    """The paper law's memory (the MLP has none)."""
    return init_state(measurement, params.base, wheel_rate)


def residual_step(state, measurement: Measurement, reference: Reference, params: ResidualParams,
                  temperature):
    """One period: ``(state, wheel_torques (2,) N·m, ResidualInfo)`` (module docstring)."""
    state, _, info = paper_step(state, measurement, reference, params.base, temperature)
    raw = residual_features(measurement, reference, info, state)
    features = (raw - params.feature_centre) * params.feature_scale
    residual = params.output_scale * mlp_output(params.mlp, features)
    tau = info.tau + residual
    limit = params.base.model.torque_max
    torques = jnp.clip(jnp.stack([0.5 * (tau - info.u_yaw), 0.5 * (tau + info.u_yaw)]),
                       -limit, limit)
    return state, torques, ResidualInfo(paper=info, features=features, residual=residual, tau=tau)


def residual_constrain(u: MLPParams, params: ResidualParams) -> ResidualParams:
    """``params`` with the MLP ``u`` (the tuned coordinates are the weights themselves)."""
    return params._replace(mlp=u)


def residual_unconstrain(params: ResidualParams) -> MLPParams:
    """The MLP's weights: what tuning moves."""
    return jax.tree.map(jnp.asarray, params.mlp)


def residual_period(params: ResidualParams):
    """The control period, the paper part's ``dt`` (s)."""
    return params.base.dt


def residual_controller(params: ResidualParams | None = None) -> Controller:
    """The paper's law plus the residual as a :class:`~twipjax.control.interface.Controller`."""
    params = residual_params() if params is None else validate_residual(params)
    return Controller(init=residual_init, step=residual_step, params=params,
                      dt=float(params.base.dt), name="residual_mlp",
                      constrain=residual_constrain, unconstrain=residual_unconstrain,
                      validate=validate_residual, period=residual_period)


def residual_from_frozen(config, model=None) -> Controller:
    """The residual law of a :class:`twipjax.control.frozen.FrozenConfig` with a ``residual``
    section (the inverse of :func:`twipjax.control.frozen.config_from_controller`); its paper part
    is :func:`~twipjax.control.controller.params_from_frozen` of the rest (``model``: the robot
    fields a file does not hold, default the paper's robot)."""
    section = getattr(config, "residual", None)
    if section is None:
        raise ValueError("residual_from_frozen: the frozen configuration has no residual section")
    base = params_from_frozen(dataclasses.replace(config, residual=None), model)
    mlp = MLPParams(w1=np.array(section["w1"], dtype=float), b1=np.array(section["b1"], dtype=float),
                    w2=np.array(section["w2"], dtype=float), b2=np.array(section["b2"], dtype=float))
    return residual_controller(ResidualParams(
        base=base, mlp=mlp, feature_centre=np.array(section["feature_centre"], dtype=float),
        feature_scale=np.array(section["feature_scale"], dtype=float),
        output_scale=float(section["output_scale"])))


RESIDUAL = residual_controller()
"""The default residual law, zero at the start
(``--controller twipjax.control.residual:RESIDUAL``)."""
