"""Test configuration: float64 everywhere (as the reference tolerances assume) and a PRNG key."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def key():
    return jax.random.PRNGKey(20230422)
