"""Test configuration: float64 everywhere (as the reference tolerances assume) and a PRNG key."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)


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
