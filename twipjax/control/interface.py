"""One controller interface for every study: a :class:`Controller` is a pair of pure functions
``(init, step)`` with its parameters, in the manner of optax's ``(init, update)`` pairs.

The contract (one example; the caller applies ``jit``, ``vmap`` and ``grad``)::

    init(measurement, params[, wheel_rate]) -> state
    step(state, measurement, reference, params, temperature) -> (state, wheel_torques, info)

* ``measurement``: a :class:`twipjax.dynamics.sensors.Measurement` of this control period, in its
  conventions (SI units; pitch θ > 0 leaning forward; encoders the wheel angle *relative to the
  body*, left then right, possibly wrapped modulo 2π; ``motor_torque`` the torque measured in the
  previous period; ``imu_acc`` the accelerometer's (a_x, a_z) of eq. (7)).
* ``reference``: a :class:`Reference` (``v_ref`` m/s, ``yaw_rate_ref`` rad/s, counter-clockwise
  positive).
* ``params``: any pytree of arrays (``jit``, ``vmap`` and ``grad`` apply to it).
* ``temperature``: () the smooth-relaxation knob, ≥ 0; 0 is the exact law that runs on the robot.
  A law with nothing to relax ignores it.
* ``wheel_rate``: (2,) rad/s, the wheels' known rates at reset (zero for a robot that starts at
  rest). ``init`` may take it as a third argument or leave it out.
* ``wheel_torques``: (2,) N·m commands (left, right), positive driving forward. The plant clips
  them to its motor limit.
* ``info``: any pytree the caller may log. The studies need only the torques. The tuning loss's
  effort and chattering terms read ``info.tau`` (the total longitudinal torque before the motor
  clip) when ``info`` has it, and the sum of ``wheel_torques`` otherwise.

A :class:`Controller` is itself a pytree whose only leaves are ``params``: ``jax.vmap`` over a
Controller whose parameters carry a leading axis runs one law with several parameter sets. The
functions, the control period ``dt`` (s) and the name are static.

``constrain(u, params) -> params`` and ``unconstrain(params) -> u`` (optional, default: the
identity) map the parameters to the unconstrained coordinates gradient and evolution-strategy
tuning move in (:mod:`twipjax.optimize.tuning`); ``validate(params) -> params`` (optional) checks
concrete parameters before any jit and raises ``ValueError`` naming the field; ``period(params)
-> dt`` (optional) reads the control period from the parameters, for a law whose period is one of
them (the closed loop then uses it, equal to ``dt``).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

from twipjax.dynamics.constants import CONTROL_PERIOD


class Reference(NamedTuple):
    """Set-points of one control period."""

    v_ref: Any  # () m/s
    yaw_rate_ref: Any  # () rad/s


def identity_constrain(u, params):
    """The default :attr:`Controller.constrain`: the unconstrained coordinates are the params."""
    del params
    return u


def identity_unconstrain(params):
    """The default :attr:`Controller.unconstrain`."""
    return params


@dataclasses.dataclass(frozen=True)
class Controller:
    """A control law: ``init`` and ``step`` (module docstring) with its default ``params``."""

    init: Callable
    step: Callable
    params: Any
    dt: Any = CONTROL_PERIOD  # s, control period (static)
    name: str = "controller"
    constrain: Callable = identity_constrain
    unconstrain: Callable = identity_unconstrain
    validate: Callable | None = None
    period: Callable | None = None  # params -> dt (s), when the period is a parameter leaf

    def replace(self, **changes) -> "Controller":
        """A copy with fields replaced (e.g. ``params``)."""
        return dataclasses.replace(self, **changes)

    def control_period(self, params=None):
        """The period the closed loop steps with: ``period(params)`` when the law reads its
        period from its parameters (then a traced period stays traced), else ``dt``."""
        if self.period is None:
            return self.dt
        return self.period(self.params if params is None else params)


jax.tree_util.register_dataclass(
    Controller, data_fields=["params"],
    meta_fields=["init", "step", "dt", "name", "constrain", "unconstrain", "validate", "period"])


def init_takes_wheel_rate(init: Callable) -> bool:
    """Whether ``init`` accepts the known wheel rates as a third positional argument."""
    try:
        sig = inspect.signature(init)
    except (TypeError, ValueError):
        return True
    positional = [p for p in sig.parameters.values()
                  if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if any(p.kind == p.VAR_POSITIONAL for p in sig.parameters.values()):
        return True
    return len(positional) >= 3


def initial_state(controller: Controller, measurement, params, wheel_rate):
    """``controller.init`` called with or without ``wheel_rate`` (module docstring)."""
    if init_takes_wheel_rate(controller.init):
        return controller.init(measurement, params, wheel_rate)
    return controller.init(measurement, params)


def check_controller(controller: Controller) -> Controller:
    """Check a :class:`Controller` before any jit; raise ``ValueError`` naming what is wrong.

    The functions must be callable, ``dt`` a finite positive number of seconds, ``params`` a
    pytree of finite numbers (its own ``validate`` runs too). Returns the controller with
    ``params`` as ``validate`` returned them.
    """
    if not isinstance(controller, Controller):
        raise ValueError(f"expected a twipjax.control.interface.Controller, got "
                         f"{type(controller).__name__}")
    for name in ("init", "step", "constrain", "unconstrain"):
        if not callable(getattr(controller, name)):
            raise ValueError(f"controller {controller.name!r}: {name} must be callable")
    try:
        dt = float(controller.dt)
    except (TypeError, ValueError):
        raise ValueError(f"controller {controller.name!r}: dt must be a number of seconds, got "
                         f"{controller.dt!r}") from None
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"controller {controller.name!r}: dt must be > 0 s, got {dt}")
    params = controller.params
    if controller.validate is not None:
        params = controller.validate(params)
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        try:
            a = np.asarray(leaf, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"controller {controller.name!r}: parameter "
                             f"{jax.tree_util.keystr(path)} is not numeric: {leaf!r}") from None
        if not np.all(np.isfinite(a)):
            raise ValueError(f"controller {controller.name!r}: parameter "
                             f"{jax.tree_util.keystr(path)} must be finite")
    return controller.replace(params=params, dt=dt)


def stack_params(controller: Controller, params_list) -> Controller:
    """``controller`` with the parameter sets of ``params_list`` stacked along a leading axis (for
    ``vmap``); every set must have the same structure and shapes."""
    params_list = list(params_list)
    if not params_list:
        raise ValueError("stack_params: no parameter sets")
    structures = {jax.tree.structure(p) for p in params_list}
    if len(structures) != 1:
        raise ValueError("stack_params: the parameter sets differ in structure")
    return controller.replace(params=jax.tree.map(lambda *xs: np.stack(xs), *params_list))


def load_controller(spec: str) -> Controller:
    """The :class:`Controller` named ``module:object`` (e.g. ``twipjax.control.lqr:LQR_TRACTION``).

    ``object`` may be a Controller or a function of no arguments that returns one. Raises
    ``ValueError`` with the reason when the module or object does not exist or is not a
    Controller.
    """
    import importlib

    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"controller {spec!r}: expected 'module:object'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"controller {spec!r}: cannot import {module_name!r} ({err})") from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"controller {spec!r}: {module_name} has no {attr!r}")
        obj = getattr(obj, part)
    if callable(obj) and not isinstance(obj, Controller):
        obj = obj()
    if not isinstance(obj, Controller):
        raise ValueError(f"controller {spec!r}: {attr} is a {type(obj).__name__}, not a Controller")
    return check_controller(obj)
