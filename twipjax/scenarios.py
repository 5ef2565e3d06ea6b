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

:data:`PROFILES` is the one definition of the reference profiles (and the ice lane) of these
scenarios, and :func:`one_patch_surface` the one template of a floor with one ice patch: the
worst-case adversary and the Monte-Carlo study build their paper scenarios from them.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from twipjax.control.controller import Reference
from twipjax.control.defaults import CONTROL_PERIOD
from twipjax.dynamics import full
from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.surface import FLOOR, ICE, Patch, Surface, make_surface

SCENARIOS = ("acceleration", "deceleration", "step_down", "solo_wheel")
DURATION = 8.0
STEP_HEIGHT = 0.15


class Profile(NamedTuple):
    """A reference profile of §4: V_ref steps from ``v_before`` to ``v_after`` at ``t_step``."""

    v_initial: float  # m/s, the robot's speed at t = 0 (rolling without slip)
    v_before: float  # m/s, V_ref for t < t_step
    v_after: float  # m/s, V_ref from t_step on
    t_step: float  # s
    ice_lane: str  # "both": the ice lies under both wheels; "left": under the left one (Y >= 0)


PROFILES = {
    "acceleration": Profile(0.0, 1.0, 2.0, 3.0, "both"),  # §4.1
    "deceleration": Profile(1.0, 1.0, 0.0, 3.0, "both"),  # §4.2
    "step_down": Profile(0.0, 1.0, 1.0, 3.0, "both"),  # §4.3: a constant 1 m/s
    "solo_wheel": Profile(0.0, 1.0, 2.0, 3.0, "left"),  # §4.4
}
"""The paper's reference profiles, by scenario (``SCENARIOS``)."""


def profile_reference(profile: Profile, t):
    """The :class:`Reference` of ``profile`` at time ``t`` (s, any shape; traceable)."""
    return Reference(jnp.where(t < profile.t_step, profile.v_before, profile.v_after),
                     jnp.zeros_like(t))


ACROSS = 1.0e6
"""m: a patch's Y bound that no track reaches (the patch spans the whole width)."""


def one_patch_surface(x_start, length, mu_s, mu_k, y_min=-ACROSS, y_max=ACROSS) -> Surface:
    """The paper's floor with one patch ``x_start <= X < x_start + length`` (m), ``y_min <= Y <
    y_max``, of friction ``(mu_s, mu_k)``; every argument may be traced (no recompilation).

    The template is built at each call, so that its arrays take the precision in force then (a
    template built at import would round a float64 run's patch to float32, or the reverse)."""
    t = make_surface([Patch(1.0, 2.0, *ICE)], floor=FLOOR)
    return t._replace(
        patch_x_start=t.patch_x_start.at[0].set(x_start),
        patch_x_end=t.patch_x_end.at[0].set(x_start + length),
        patch_y_min=t.patch_y_min.at[0].set(y_min),
        patch_y_max=t.patch_y_max.at[0].set(y_max),
        patch_mu_s=t.patch_mu_s.at[0].set(mu_s),
        patch_mu_k=t.patch_mu_k.at[0].set(mu_k),
    )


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
        return [(1.0 * ice_scale, 4.0 * ice_scale, PROFILES[name].ice_lane)], None
    raise ValueError(f"unknown scenario {name!r}; expected one of {list(SCENARIOS)}")


def paper_scenario(name: str, robot: RobotParams, *, dt: float = CONTROL_PERIOD,
                   duration: float = DURATION,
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
    profile = PROFILES[name]
    v_ref = np.where(t < profile.t_step, profile.v_before, profile.v_after)
    v0 = profile.v_initial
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


def reference_at(reference: Reference, dt: float = CONTROL_PERIOD):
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
