import jax
import jax.numpy as jnp
import numpy as np

from twipjax.smoothing import soft_clip, soft_relu, soft_sign, soft_step

X = jnp.linspace(-3.0, 3.0, 61)


def test_exact_at_zero_temperature():
    np.testing.assert_array_equal(soft_step(X, 0.0), (X > 0).astype(float))
    np.testing.assert_array_equal(soft_sign(X, 0.0), jnp.sign(X))
    np.testing.assert_array_equal(soft_relu(X, 0.0), jnp.maximum(X, 0))
    np.testing.assert_array_equal(soft_clip(X, 1.5, 0.0), jnp.clip(X, -1.5, 1.5))


def test_relaxation_converges_as_temperature_vanishes():
    errs = [float(jnp.max(jnp.abs(soft_clip(X, 1.5, t) - jnp.clip(X, -1.5, 1.5))))
            for t in (0.3, 0.1, 0.01, 0.001)]
    assert all(a > b for a, b in zip(errs, errs[1:]))
    assert errs[-1] < 1e-3
    far = jnp.abs(X) > 0.2
    step_err = jnp.abs(soft_step(X, 0.01) - (X > 0))
    assert float(jnp.max(jnp.where(far, step_err, 0.0))) < 1e-6


def test_gradients_finite_in_exact_mode():
    for f in (lambda x: soft_step(x, 0.0), lambda x: soft_clip(x, 1.0, 0.0),
              lambda x: soft_relu(x, 0.0)):
        g = jax.vmap(jax.grad(f))(X)
        assert bool(jnp.all(jnp.isfinite(g)))
    # gradient with respect to the temperature itself is finite at T = 0
    assert jnp.isfinite(jax.grad(lambda t: soft_clip(0.7, 1.0, t))(0.0))
