"""Velocity-level stick/slip friction: one law for the exact and the smooth contact models.

Explicit integration of a stiff regularised friction (``F = -mu N tanh(v / eps)``) is unstable at
``dt = 1 ms`` for a TWIP: the wheel-slip mode has an effective mass of a few kg against a friction
slope of ~1e5 N·s/m. twipjax therefore works with *impulses* over one time step, as time-stepping
engines do. Given the impulse ``p_req`` that would make the contact's slip velocity zero at the end
of the step (the sticking impulse) and the normal impulse ``p_n``:

* **exact** (``T = 0``): stick, ``p = p_req``, while ``|p_req| <= mu_s p_n`` (inside the static cone);
  otherwise slide with the kinetic impulse ``p = mu_k p_n p_req / |p_req|``.
* **smooth** (``T > 0``): the stick/slide choice becomes a logistic gate on
  ``(mu_s p_n - |p_req|) / scale`` and the sliding direction ``p_req / sqrt(|p_req|² + (T scale)²)``.
  ``T`` is dimensionless (a friction-coefficient-like width) and ``scale`` is an impulse, N·s
  (the models use the robot's weight times ``dt``).

The impulse is a vector along the tangential directions of one contact, shape ``(k,)``; with
``k = 2`` the law is an isotropic disc cone. Both plant models call it with ``k = 1``: the
longitudinal model for its lumped wheel, the full model once per friction row (each wheel's
longitudinal slip and the axle's lateral slip).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from twipjax.smoothing import soft_step


def _norm(p, eps):
    """``sqrt(|p|² + eps²)`` with a NaN-free gradient at ``p = 0, eps = 0``."""
    sq = jnp.sum(p * p, axis=-1) + eps * eps
    safe = jnp.where(sq > 0, sq, 1.0)
    return jnp.where(sq > 0, jnp.sqrt(safe), 0.0)


def friction_impulse(p_req, p_normal, mu_s, mu_k, temperature, scale):
    """Tangential friction impulse (N·s) of one contact over one step (see module docstring).

    ``p_req``: (k,) sticking impulse; ``p_normal``: () normal impulse >= 0; ``mu_s``, ``mu_k``: ();
    ``temperature``: () >= 0; ``scale``: () > 0 impulse scale. Returns (k,).
    """
    magnitude = _norm(p_req, 0.0)
    gate = soft_step((mu_s * p_normal - magnitude) / scale, temperature)
    length = _norm(p_req, temperature * scale)
    direction = p_req / jnp.where(length > 0, length, 1.0)[..., None]
    slide = mu_k * p_normal * direction
    return gate * p_req + (1.0 - gate) * slide


class ContactSmoothing(NamedTuple):
    """Temperatures of the contact model; all zeros (the default) is the exact model."""

    friction: Any = 0.0  # () dimensionless, stick/slip gate and sliding direction
    terrain: Any = 0.0  # () m, width of the patch and step-edge ramps


EXACT_CONTACT = ContactSmoothing()
