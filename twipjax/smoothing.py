"""Temperature-controlled relaxations of the non-smooth primitives used by twipjax.

Every function takes a ``temperature`` ``T >= 0`` (a traced scalar, so it can be annealed without
recompiling). At ``T == 0`` each function is *exactly* the non-smooth primitive; for ``T > 0`` it is
a smooth relaxation that converges to it as ``T -> 0``. The friction law, the ground profile and the
switching MTT limiter all go through these functions, so the exact and the smooth models share one
code path.

The smooth branch is evaluated with a safe temperature (1) where ``T == 0``, so no gradient path in
the exact mode produces NaN (the double-``where`` pattern).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _is_smooth(temperature):
    t = jnp.asarray(temperature)
    return t > 0, jnp.where(t > 0, t, 1.0)


def soft_step(x, temperature):
    """Heaviside ``H(x)`` (``H(0) = 0``) at ``T = 0``; logistic ``sigmoid(x / T)`` for ``T > 0``."""
    smooth, t = _is_smooth(temperature)
    x = jnp.asarray(x)
    return jnp.where(smooth, jax.nn.sigmoid(x / t), (x > 0).astype(x.dtype))


def soft_sign(x, temperature):
    """``sign(x)`` at ``T = 0``; ``tanh(x / T)`` for ``T > 0``."""
    smooth, t = _is_smooth(temperature)
    return jnp.where(smooth, jnp.tanh(x / t), jnp.sign(x))


def soft_relu(x, temperature):
    """``max(x, 0)`` at ``T = 0``; ``T * softplus(x / T)`` for ``T > 0`` (always above the ReLU)."""
    smooth, t = _is_smooth(temperature)
    return jnp.where(smooth, t * jax.nn.softplus(x / t), jnp.maximum(x, 0.0))


def soft_clip(x, limit, temperature):
    """``clip(x, -limit, limit)`` at ``T = 0``; a smooth, odd relaxation for ``T > 0``.

    ``limit`` must be non-negative. Built from two :func:`soft_relu` hinges, so the relaxation is
    exactly odd and equals ``x`` to within ``T * softplus(-limit / T)`` inside the band.
    """
    return x - soft_relu(x - limit, temperature) + soft_relu(-x - limit, temperature)
