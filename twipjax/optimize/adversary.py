"""Worst-case surfaces: a gradient adversary over the ice patch (start, length, μ_k).

One ice patch under both wheels (or one wheel), inside a box of layouts and frictions
(:class:`SurfaceBox`; ``μ_s = μ_k / mu_k_ratio``, the paper's ice has ratio 0.5). The adversary
ascends a smooth *fall objective* of the closed loop with respect to the patch itself: an
unconstrained ``z`` (3,) maps into the box through a logistic, so every iterate is a valid
surface. The objective is the soft maximum of the pitch over the horizon,
``δ log mean_k exp(|θ_k| / δ)`` (rad, δ = 1°) over the periods after ``IGNORE_START_S`` (the
start-up lean from rest is the same on every surface): it tracks the peak lean, which is what a fall
needs, and has a gradient long before the robot falls (a fall freezes the plant beyond 50°, so
the objective saturates there). It is evaluated on
the smooth model: the limiter at ``temperature``, the stick/slip friction at
``friction_temperature`` and the patch edges as logistic ramps of ``terrain_temperature`` metres.
A candidate counts only when the *exact* simulation (every temperature 0) of the same surface
falls (:func:`exact_summary`).

Scenarios are the paper's reference profiles (§4, :data:`twipjax.scenarios.PROFILES`):
``acceleration`` (from rest, V_ref 1 → 2 m/s at 3 s), ``deceleration`` (1 m/s, V_ref 1 → 0 at
3 s) and ``solo_wheel`` (the acceleration profile, the ice under the left wheel only; full model
only). The patch is :func:`twipjax.scenarios.one_patch_surface`.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from twipjax import sim
from twipjax.control.controller import ControllerParams
from twipjax.control.interface import Controller
from twipjax.dynamics import full, longitudinal
from twipjax.dynamics.friction import ContactSmoothing
from twipjax.dynamics.params import RobotParams
from twipjax.scenarios import ACROSS, PROFILES, one_patch_surface, profile_reference

SCENARIOS = ("acceleration", "deceleration", "solo_wheel")
SOFTMAX_WIDTH_DEG = 1.0
IGNORE_START_S = 1.0


class SurfaceBox(NamedTuple):
    """Where the adversary may put the patch (each a (low, high) range)."""

    patch_start: tuple = (0.3, 4.0)  # m
    patch_length: tuple = (0.3, 6.0)  # m
    mu_k: tuple = (0.12, 0.6)
    mu_k_ratio: float = 0.5  # μ_k / μ_s


class SurfaceParams(NamedTuple):
    """One ice patch the adversary proposes (a pytree; each field a () array, traceable).

    ``patch_start``: m, the world X at which the patch begins (the robot starts at X = 0 and
    drives towards +X); ``patch_length``: m, its extent along X; ``mu_k``: its kinetic friction
    coefficient (μ_s = μ_k / ``SurfaceBox.mu_k_ratio``). :func:`to_params` maps an unconstrained
    ``z`` into a box, :func:`from_params` back.
    """

    patch_start: Any  # () m
    patch_length: Any  # () m
    mu_k: Any  # ()


def check_box(box: SurfaceBox) -> SurfaceBox:
    """``ValueError`` naming the field for an empty or unphysical box."""
    for name in ("patch_start", "patch_length", "mu_k"):
        lo, hi = getattr(box, name)
        if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
            raise ValueError(f"surface box field {name!r}: need finite low < high, got {lo}, {hi}")
    if box.patch_length[0] <= 0:
        raise ValueError("surface box field 'patch_length': lengths must be > 0")
    if box.mu_k[0] < 0:
        raise ValueError(f"surface box field 'mu_k': μ must be >= 0, got {box.mu_k}")
    if not 0 < box.mu_k_ratio <= 1:
        raise ValueError("surface box field 'mu_k_ratio': need 0 < μ_k / μ_s <= 1")
    return box


def check_scenario(name: str) -> str:
    """``name`` if it is one of :data:`SCENARIOS`, else a ``ValueError`` listing them."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; expected one of {list(SCENARIOS)}")
    return name


def to_params(z, box: SurfaceBox) -> SurfaceParams:
    """Unconstrained ``z`` (3,) -> a surface inside the box (logistic per coordinate)."""
    s = jax.nn.sigmoid(z)
    lo = jnp.array([box.patch_start[0], box.patch_length[0], box.mu_k[0]])
    hi = jnp.array([box.patch_start[1], box.patch_length[1], box.mu_k[1]])
    v = lo + s * (hi - lo)
    return SurfaceParams(v[0], v[1], v[2])


def from_params(p: SurfaceParams, box: SurfaceBox):
    """The unconstrained ``z`` (3,) of a surface in the box, the inverse of :func:`to_params`.

    The coordinates (patch start, length, μ_k) are taken to the unit interval, clipped to
    [1e-6, 1 − 1e-6] (a surface on or beyond the box's edge maps to a finite ``z`` near it), and
    through the logit.
    """
    lo = jnp.array([box.patch_start[0], box.patch_length[0], box.mu_k[0]])
    hi = jnp.array([box.patch_start[1], box.patch_length[1], box.mu_k[1]])
    u = (jnp.stack([p.patch_start, p.patch_length, p.mu_k]) - lo) / (hi - lo)
    u = jnp.clip(u, 1e-6, 1 - 1e-6)
    return jnp.log(u) - jnp.log1p(-u)


def surface_of(p: SurfaceParams, box: SurfaceBox, lane: str = "both"):
    """The :class:`~twipjax.dynamics.surface.Surface` of one patch (floor elsewhere)."""
    return one_patch_surface(p.patch_start, p.patch_length, p.mu_k / box.mu_k_ratio, p.mu_k,
                             y_min=0.0 if lane == "left" else -ACROSS)


def _setup(scenario, robot, plant):
    profile = PROFILES[check_scenario(scenario)]
    v0, lane = profile.v_initial, profile.ice_lane
    if plant == "longitudinal":
        if lane != "both":
            raise ValueError(f"scenario {scenario!r} needs the full plant (ice under one wheel)")
        init = longitudinal.rolling_state(robot, v=v0)
    else:
        init = full.rolling_state(robot, v=v0)

    def reference(t):
        return profile_reference(profile, t)

    return init, reference, lane


def fall_objective(z, box: SurfaceBox, scenario: str, controller: Controller | ControllerParams,
                   robot: RobotParams, steps: int, temperature=0.01, friction_temperature=0.01,
                   terrain_temperature=0.05, plant: str = "longitudinal"):
    """Smooth fall objective of the surface ``to_params(z, box)`` (module docstring); ascend it.

    ``controller``: any :class:`~twipjax.control.interface.Controller` (or the paper's
    ``ControllerParams``), run at limiter temperature ``temperature``."""
    init, reference, lane = _setup(scenario, robot, plant)
    surface = surface_of(to_params(z, box), box, lane)
    width = math.radians(SOFTMAX_WIDTH_DEG)
    def reduce(acc, row, k, was_stopped, bad):  # running log-sum-exp, stable
        peak, total = acc
        x = jnp.where(row.t > IGNORE_START_S, jnp.abs(row.pitch) / width, 0.0)
        new_peak = jnp.maximum(peak, x)
        return new_peak, total * jnp.exp(peak - new_peak) + jnp.exp(x - new_peak)

    peak, total = sim.simulate_reduce(
        plant, init, reference, steps, robot, surface, controller, reduce,
        (jnp.zeros(()), jnp.zeros(())),
        smoothing=ContactSmoothing(friction=friction_temperature, terrain=terrain_temperature),
        temperature=temperature)
    return width * (peak + jnp.log(total / steps))


def exact_summary(p: SurfaceParams, box: SurfaceBox, scenario: str,
                  controller: Controller | ControllerParams,
                  robot: RobotParams, steps: int, plant: str = "longitudinal") -> sim.Summary:
    """The exact closed loop (all temperatures 0) on the surface ``p``."""
    init, reference, lane = _setup(scenario, robot, plant)
    return sim.simulate_summary(plant, init, reference, steps, robot, surface_of(p, box, lane),
                                controller, temperature=0.0)


def sample_box(key, box: SurfaceBox) -> SurfaceParams:
    """A surface drawn uniformly from the box (the random-search baseline)."""
    u = jax.random.uniform(key, (3,))
    lo = jnp.array([box.patch_start[0], box.patch_length[0], box.mu_k[0]])
    hi = jnp.array([box.patch_start[1], box.patch_length[1], box.mu_k[1]])
    v = lo + u * (hi - lo)
    return SurfaceParams(v[0], v[1], v[2])
