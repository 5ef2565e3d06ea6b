"""Driving surfaces as data: friction patches and a step edge, one pytree for every layout.

Notation and units
------------------
* World frame: ``X`` forward along the test track (m), ``Y`` to the left (m), ``Z`` up.
* ``mu_s`` static and ``mu_k`` kinetic friction coefficients (dimensionless, ``0 <= mu_k <= mu_s``).
* A *patch* is the rectangle ``x_start <= X < x_end``, ``y_min <= Y < y_max`` with its own
  ``mu_s``/``mu_k``. A lane under one wheel only is a patch with a finite ``y`` band. Later patches
  override earlier ones. Unused patch slots are empty rectangles far away, so every layout has the
  same shapes and the same compiled function (layouts can be ``vmap``-ed).
* The ground is flat at height ``step_height`` for ``X < step_x`` and at height 0 beyond it: a step
  *down* of ``step_height`` metres at ``X = step_x`` (``step_height = 0``: no step).

The paper's surfaces (§4): the normal floor ``mu_s = 0.8, mu_k = 0.6`` and ice ``mu_s = 0.2,
mu_k = 0.1``.

``friction_at`` and ``ground_height`` take a spatial temperature ``T`` (m): at ``T = 0`` patch and
step boundaries are sharp; for ``T > 0`` they are logistic ramps of width ~``T``, which makes the
simulation differentiable with respect to the patch layout.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Sequence

import jax.numpy as jnp

from twipjax.smoothing import soft_step

MAX_PATCHES = 4
"""Patch slots in every :class:`Surface` (a static shape)."""

FLOOR = (0.8, 0.6)
"""The paper's normal indoor floor, ``(mu_s, mu_k)``."""
ICE = (0.2, 0.1)
"""The paper's icy road, ``(mu_s, mu_k)``."""

_FAR = 1.0e6  # m; the corner of an unused patch slot, far beyond any track


class Surface(NamedTuple):
    """A driving surface. Shapes are per example; ``P = MAX_PATCHES``."""

    mu_s: Any  # () static friction coefficient of the base floor
    mu_k: Any  # () kinetic friction coefficient of the base floor
    patch_x_start: Any  # (P,) m
    patch_x_end: Any  # (P,) m
    patch_y_min: Any  # (P,) m
    patch_y_max: Any  # (P,) m
    patch_mu_s: Any  # (P,)
    patch_mu_k: Any  # (P,)
    step_x: Any  # () m, X of the step edge
    step_height: Any  # () m, height of the upper level (X < step_x) above the lower one


class Patch(NamedTuple):
    """One friction patch (host-side description used by :func:`make_surface`)."""

    x_start: float
    x_end: float
    mu_s: float
    mu_k: float
    y_min: float = -math.inf
    y_max: float = math.inf


def _check_mu(mu_s, mu_k, where):
    for name, v in (("mu_s", mu_s), ("mu_k", mu_k)):
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise ValueError(f"{where} {name}: must be a finite number, got {v!r}")
        if v < 0:
            raise ValueError(f"{where} {name}: friction must be >= 0, got {v}")
    if mu_k > mu_s:
        raise ValueError(f"{where}: mu_k ({mu_k}) must not exceed mu_s ({mu_s})")


def make_surface(
    patches: Sequence[Patch] = (),
    floor: tuple[float, float] = FLOOR,
    step_x: float = _FAR,
    step_height: float = 0.0,
) -> Surface:
    """Validate a host-side description and pack it into a :class:`Surface` pytree.

    Raises ``ValueError`` for negative or non-finite friction, ``mu_k > mu_s``, an empty or inverted
    patch, more than ``MAX_PATCHES`` patches, or a negative step height.
    """
    _check_mu(float(floor[0]), float(floor[1]), "floor")
    if len(patches) > MAX_PATCHES:
        raise ValueError(f"at most {MAX_PATCHES} patches, got {len(patches)}")
    cols = {k: [] for k in ("x0", "x1", "y0", "y1", "ms", "mk")}
    for i, p in enumerate(patches):
        p = Patch(*p)
        _check_mu(float(p.mu_s), float(p.mu_k), f"patch {i}")
        if not (math.isfinite(p.x_start) and math.isfinite(p.x_end)) or p.x_end <= p.x_start:
            raise ValueError(f"patch {i}: need finite x_start < x_end, got {p.x_start}, {p.x_end}")
        if math.isnan(p.y_min) or math.isnan(p.y_max) or p.y_max <= p.y_min:
            raise ValueError(f"patch {i}: need y_min < y_max, got {p.y_min}, {p.y_max}")
        cols["x0"].append(p.x_start)
        cols["x1"].append(p.x_end)
        cols["y0"].append(max(p.y_min, -_FAR))
        cols["y1"].append(min(p.y_max, _FAR))
        cols["ms"].append(float(p.mu_s))
        cols["mk"].append(float(p.mu_k))
    for _ in range(MAX_PATCHES - len(patches)):
        for k, v in zip(cols, (_FAR, _FAR, _FAR, _FAR, floor[0], floor[1])):
            cols[k].append(v)
    if not (math.isfinite(step_x) and math.isfinite(step_height)) or step_height < 0:
        raise ValueError(f"step: need finite step_x and step_height >= 0, got {step_x}, {step_height}")
    return Surface(
        mu_s=jnp.asarray(float(floor[0])),
        mu_k=jnp.asarray(float(floor[1])),
        patch_x_start=jnp.asarray(cols["x0"]),
        patch_x_end=jnp.asarray(cols["x1"]),
        patch_y_min=jnp.asarray(cols["y0"]),
        patch_y_max=jnp.asarray(cols["y1"]),
        patch_mu_s=jnp.asarray(cols["ms"]),
        patch_mu_k=jnp.asarray(cols["mk"]),
        step_x=jnp.asarray(float(step_x)),
        step_height=jnp.asarray(float(step_height)),
    )


def friction_at(surface: Surface, x, y, temperature=0.0):
    """``(mu_s, mu_k)`` under the point ``(x, y)`` (m); later patches override earlier ones."""
    mu_s, mu_k = surface.mu_s, surface.mu_k
    for i in range(MAX_PATCHES):
        inside = (
            soft_step(x - surface.patch_x_start[i], temperature)
            * soft_step(surface.patch_x_end[i] - x, temperature)
            * soft_step(y - surface.patch_y_min[i], temperature)
            * soft_step(surface.patch_y_max[i] - y, temperature)
        )
        mu_s = mu_s + inside * (surface.patch_mu_s[i] - mu_s)
        mu_k = mu_k + inside * (surface.patch_mu_k[i] - mu_k)
    return mu_s, mu_k


def ground_height(surface: Surface, x, temperature=0.0):
    """Ground height (m) under ``X = x``: ``step_height`` before the step edge, 0 after it."""
    return surface.step_height * soft_step(surface.step_x - x, temperature)
