"""The four simulated scenarios of the paper's §4, as data (one pytree each, same shapes).

Every scenario runs on the full model (so that the four can be ``vmap``-ed together) for
``duration`` seconds at the control period ``dt``. Positions are along the track (world X, m);
the robot starts at X = 0 heading along +X. Floors are the paper's μ_s 0.8 / μ_k 0.6, ice is
μ_s 0.2 / μ_k 0.1. The paper gives times, not positions; the positions below were chosen from the
robot's trajectory on the plain floor so that the events happen when the paper says:

==================  =========================================================================
``acceleration``    from rest, V_ref = 1 m/s, stepping to 2 m/s at t = 3 s; ice for
                    1.0 <= X < 4.0 m (the robot is on it from t ≈ 2.2 s, through the step)
``deceleration``    rolling at 1 m/s, V_ref = 1 m/s, then 0 at t = 3 s; ice for 1.5 <= X < 6.0 m
                    (entered at t ≈ 1.5 s; the robot has to stop on it)
``step_down``       from rest, V_ref = 1 m/s; a 0.15 m step down at X = 1.2 m (reached at
                    t ≈ 2.4 s), normal floor on both levels
``solo_wheel``      as ``acceleration``, but the ice lies under the left wheel only (Y >= 0);
                    the yaw-rate loop holds ψ̇_ref = 0
==================  =========================================================================

``ice_scale`` stretches the ice boundaries about X = 0 (the robustness tests use ±20 %) and
``ice`` replaces the ice's ``(mu_s, mu_k)``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from twipjax.control.controller import Reference
from twipjax.dynamics import full
from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.surface import FLOOR, ICE, Patch, Surface, make_surface

SCENARIOS = ("acceleration", "deceleration", "step_down", "solo_wheel")
DURATION = 8.0
STEP_HEIGHT = 0.15


class ScenarioData(NamedTuple):
    """Everything a closed-loop run needs besides the robot and the controller."""

    surface: Surface
    reference: Reference  # each (n,)
    initial_state: Any  # full.FullState, or mjx.Data for the MJX plants


class ScenarioInfo(NamedTuple):
    """Host-side description, for plots and outcome checks."""

    name: str
    ice: tuple  # ((x_start, x_end, lane), ...) with lane "both" or "left"
    step_x: float | None


def _layout(name: str, ice_scale: float):
    if name == "acceleration":
        return [(1.0 * ice_scale, 4.0 * ice_scale, "both")], None
    if name == "deceleration":
        return [(1.5 * ice_scale, 6.0 * ice_scale, "both")], None
    if name == "step_down":
        return [], 1.2
    if name == "solo_wheel":
        return [(1.0 * ice_scale, 4.0 * ice_scale, "left")], None
    raise ValueError(f"unknown scenario {name!r}; expected one of {list(SCENARIOS)}")


def paper_scenario(name: str, robot: RobotParams, *, dt: float = 1e-3, duration: float = DURATION,
                   ice_scale: float = 1.0, ice: tuple[float, float] = ICE, plant: str = "full",
                   ) -> tuple[ScenarioData, ScenarioInfo]:
    """Build one scenario for ``plant`` (``"full"`` or an MJX plant); ``ValueError`` if unknown."""
    sections, step_x = _layout(name, ice_scale)
    patches = [Patch(a, b, *ice, y_min=0.0 if lane == "left" else -np.inf)
               for a, b, lane in sections]
    if step_x is None:
        surface = make_surface(patches, floor=FLOOR)
    else:
        surface = make_surface(patches, floor=FLOOR, step_x=step_x, step_height=STEP_HEIGHT)
    n = int(round(duration / dt))
    t = np.arange(n) * dt
    if name in ("acceleration", "solo_wheel"):
        v_ref, v0 = np.where(t < 3.0, 1.0, 2.0), 0.0
    elif name == "deceleration":
        v_ref, v0 = np.where(t < 3.0, 1.0, 0.0), 1.0
    else:
        v_ref, v0 = np.ones(n), 0.0
    ground = STEP_HEIGHT if step_x is not None else 0.0
    if plant == "full":
        initial = full.rolling_state(robot, v=v0, ground=ground)
    elif plant.startswith("mjx"):
        from twipjax.dynamics import mjx_plant

        options = mjx_plant.PLANT_OPTIONS[plant]
        initial = mjx_plant.rolling_state(robot, v=v0, ground=ground, surface=surface,
                                          options=options)
    else:
        raise ValueError(f"paper scenarios run on 'full' or an MJX plant, not {plant!r}")
    data = ScenarioData(
        surface=surface,
        reference=Reference(jnp.asarray(v_ref), jnp.zeros(n)),
        initial_state=initial,
    )
    return data, ScenarioInfo(name, tuple(sections), step_x)


def reference_at(reference: Reference, dt: float = 1e-3):
    """``t -> Reference`` that looks up a per-period profile (each leaf (n,)) at period round(t/dt),
    held at its ends: the form :func:`twipjax.sim.simulate_reduce` takes."""
    n = jnp.shape(reference.v_ref)[0]

    def at(t):
        k = jnp.clip(jnp.round(t / dt).astype(jnp.int32), 0, n - 1)
        return Reference(reference.v_ref[k], reference.yaw_rate_ref[k])

    return at


def stack(items: list[Any]):
    """Stack pytrees along a new leading axis (for ``vmap``)."""
    import jax

    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *items)
