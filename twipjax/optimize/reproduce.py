"""The paper's scenario × controller grid as one vmapped closed-loop simulation.

``grid(robot, ...)`` builds the stacked inputs on the host; ``simulate_grid`` is a pure function
of them (the caller applies ``jax.jit``), so the twelve runs of §4 compile once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from twipjax import sim
from twipjax.control.controller import MODES, paper_controller
from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.sensors import IDEAL_SENSORS, SensorConfig
from twipjax.dynamics.surface import ICE
from twipjax.optimize.outcomes import Outcome, outcome
from twipjax.scenarios import SCENARIOS, paper_scenario, reference_at, stack

CONTROLLERS = tuple(MODES)


def grid(robot: RobotParams, scenarios=SCENARIOS, controllers=CONTROLLERS, *, ice_scale=1.0,
         ice=ICE, controller_overrides=None, plant="full"):
    """Host-side inputs: ``(cases, data, ctrl)`` with ``cases`` a list of (scenario, controller)."""
    overrides = controller_overrides or {}
    cases, data, ctrl = [], [], []
    for name in scenarios:
        d, _ = paper_scenario(name, robot, ice_scale=ice_scale, ice=ice, plant=plant)
        for mode in controllers:
            cases.append((name, mode))
            data.append(d)
            ctrl.append(paper_controller(mode, model=robot, **overrides))
    return cases, stack(data), stack(ctrl)


def ice_sweep(robot: RobotParams, scenario: str, controllers, mu_ks, *, mu_k_ratio=0.5,
              duration=None):
    """Host-side inputs for the paper's layout of ``scenario`` with the ice's μ_k in ``mu_ks``
    (μ_s = μ_k / ``mu_k_ratio``; the paper's ice has 0.5), each under every controller of the
    list ``controllers``: ``(cases, data, ctrl)`` with ``cases`` a list of (μ_k, controller index).
    """
    kwargs = {} if duration is None else {"duration": duration}
    cases, data, ctrl = [], [], []
    for mu in mu_ks:
        d, _ = paper_scenario(scenario, robot, ice=(float(mu) / mu_k_ratio, float(mu)), **kwargs)
        for i, c in enumerate(controllers):
            cases.append((float(mu), i))
            data.append(d)
            ctrl.append(c)
    return cases, stack(data), stack(ctrl)


def simulate_grid(robot: RobotParams, data, ctrl, sensors: SensorConfig = IDEAL_SENSORS, key=None,
                  plant="full"):
    """Vmapped :func:`twipjax.sim.simulate` over the leading axis of the inputs."""
    key = jax.random.PRNGKey(0) if key is None else key

    def one(d, c):
        return sim.simulate(plant, d.initial_state, d.reference, robot, d.surface, c, sensors, key)

    return jax.vmap(one)(data, ctrl)


def grid_outcomes(robot: RobotParams, data, ctrl, plant="full") -> Outcome:
    """:class:`~twipjax.optimize.outcomes.Outcome` of every cell of :func:`simulate_grid` (ideal
    sensors). The scenario and the controller (its ``mode`` too) are data, so one ``jit`` of this
    serves every scenario and controller of the same shapes."""
    return jax.vmap(outcome)(simulate_grid(robot, data, ctrl, plant=plant))


def simulate_grid_trials(robot: RobotParams, data, ctrl, trials: int, sensors: SensorConfig,
                         seed: int = 0, plant="full", dt: float = 1e-3):
    """:class:`twipjax.sim.Summary` of every grid cell over ``trials`` seeded sensor realisations.

    Trial ``j`` draws its sensor noise from ``fold_in(PRNGKey(seed), j)`` in every cell (common
    random numbers across cells). Leaves are (cells, trials). Pure; the caller applies ``jit``.
    """
    steps = data.reference.v_ref.shape[-1]
    keys = jax.vmap(lambda j: jax.random.fold_in(jax.random.PRNGKey(seed), j))(jnp.arange(trials))

    def one(d, c, key):
        return sim.simulate_summary(plant, d.initial_state, reference_at(d.reference, dt), steps,
                                    robot, d.surface, c, sensors, key)

    per_cell = jax.vmap(one, in_axes=(None, None, 0))
    return jax.vmap(per_cell, in_axes=(0, 0, None))(data, ctrl, keys)
