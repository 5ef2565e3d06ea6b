"""Test configuration: float64 everywhere (as the reference tolerances assume) and a PRNG key."""

import os

import jax
import pytest
from hypothesis import HealthCheck, settings

# Property-based tests (tests/test_hostile_inputs.py) take their example counts as multiples of
# the profile's max_examples: "ci" (default) runs over 10 000 generated cases in total with a
# fixed seed; "nightly" (TWIPJAX_PROFILE=nightly) runs 20x as many with a fresh seed each time.
settings.register_profile("ci", max_examples=100, derandomize=True, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("nightly", max_examples=2000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
PROFILE = os.environ.get("TWIPJAX_PROFILE", "ci")
if PROFILE not in ("ci", "nightly"):
    raise ValueError(f"TWIPJAX_PROFILE={PROFILE!r}: expected 'ci' or 'nightly'")
settings.load_profile(PROFILE)

jax.config.update("jax_enable_x64", True)

# One persistent XLA compilation cache for the whole run: both xdist workers and every script the
# tests launch as a subprocess inherit JAX_COMPILATION_CACHE_DIR from the process that set it
# first (the xdist controller), and reuse each other's compiles of the same program instead of
# compiling it again. A fresh directory per test run; TWIPJAX_TEST_JAX_CACHE=0 turns it off.
if os.environ.get("TWIPJAX_TEST_JAX_CACHE", "1") != "0" and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import tempfile

    _cache = tempfile.mkdtemp(prefix="twipjax-test-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    jax.config.update("jax_compilation_cache_dir", _cache)


@pytest.fixture
def key():
    return jax.random.PRNGKey(20230422)


@pytest.fixture(scope="session")
def paper_grid_run():
    """The paper's 4 scenarios × 3 controllers on the full model: (cases, data, trajectories)."""
    from twipjax.dynamics.params import paper_robot
    from twipjax.optimize import reproduce

    robot = paper_robot()
    cases, data, ctrl = reproduce.grid(robot)
    traj = jax.jit(lambda d, c: reproduce.simulate_grid(robot, d, c))(data, ctrl)
    return cases, data, traj
