"""The paper's §4 outcomes on the analytic (full) model, and that they are not a knife-edge."""

import itertools

import jax
import numpy as np
import pytest

from twipjax.control.controller import paper_controller
from twipjax.dynamics.params import paper_robot
from twipjax.optimize import reproduce
from twipjax.optimize.outcomes import outcome
from twipjax.scenarios import paper_scenario, stack

P = paper_robot()
ICE_SCENARIOS = ("acceleration", "deceleration", "solo_wheel")


@pytest.fixture(scope="module")
def paper_grid(paper_grid_run):
    cases, _, traj = paper_grid_run
    return dict(zip(cases, range(len(cases)))), traj, jax.vmap(outcome)(traj)


def test_pid_falls_and_proposed_passes_the_ice(paper_grid):
    index, traj, out = paper_grid
    for name in ("acceleration", "deceleration"):
        assert bool(out.fell[index[(name, "pid")]]), name
    for name in ICE_SCENARIOS + ("step_down",):
        assert not bool(out.fell[index[(name, "proposed")]]), name
    for name in ("acceleration", "solo_wheel"):  # leaves the icy section
        _, info = paper_scenario(name, P)
        assert float(out.final_position_m[index[(name, "proposed")]]) > info.ice[0][1]
    dec = index[("deceleration", "proposed")]
    _, info = paper_scenario("deceleration", P)
    assert abs(float(traj.v[dec, -1])) < 0.1  # it comes (nearly: slow PI pole) to a stop ...
    assert info.ice[0][0] < float(traj.x[dec, -1]) < info.ice[0][1]  # ... on the ice, as in §4.2
    # the slip indicator engaged the limiter in every ice scenario
    for name in ICE_SCENARIOS:
        assert float(traj.info.limiter[index[(name, "proposed")]].max()) == 1.0


def test_step_down_proposed_has_the_smallest_pitch_excursion(paper_grid):
    """The paper's step_down claim, and why it holds here only as a tie with PID (README): the
    proposed limit does engage at the landing, but never binds, so its torques are PID's; the
    conventional MTTE's limit binds and leaves a larger excursion after the edge."""
    index, traj, _ = paper_grid
    edge = paper_scenario("step_down", P)[1].step_x
    excursion, run = {}, {}
    for mode in reproduce.CONTROLLERS:
        i = index[("step_down", mode)]
        run[mode] = jax.tree.map(lambda x, i=i: np.asarray(x[i]), traj)
        after = run[mode].x >= edge
        excursion[mode] = float(np.max(np.abs(run[mode].pitch[after])))
        airborne = run[mode].normal_force == 0.0
        assert airborne.sum() > 100  # it flew (174 ms)
        assert np.max(np.abs(run[mode].torque[airborne])) < 1.0  # small torques in the air
        assert excursion[mode] < np.radians(2.5)  # the landing barely disturbs the pitch
    info = run["proposed"].info
    on = info.limiter > 0.5
    assert on.any() and float(info.eta.max()) > 0.1  # free-spinning wheels in the air trip η
    c = paper_controller("proposed")
    bound = np.abs(info.tau_max[on]) + c.mtt_slew_rate * c.dt
    assert np.all(np.abs(info.u_vel_command[on]) <= bound)  # ... but the limit does not bind
    np.testing.assert_array_equal(run["proposed"].torque, run["pid"].torque)
    assert np.max(np.abs(run["mtte"].torque - run["pid"].torque)) > 1.0  # MTTE's limit binds
    assert excursion["proposed"] == excursion["pid"] < excursion["mtte"], excursion


def test_documented_deviations_from_the_paper(paper_grid):
    """Pinned so that a change is noticed: see the README, "Where we differ from the paper"."""
    index, _, out = paper_grid
    for name in ICE_SCENARIOS:
        assert not bool(out.fell[index[(name, "mtte")]]), name  # paper: falls
    assert not bool(out.fell[index[("solo_wheel", "pid")]])  # paper: falls


@pytest.mark.slow
def test_outcomes_hold_for_plus_minus_20_percent():
    """I₂, J_W and the ice boundaries at ±20 % (all 8 corners)."""
    corners = list(itertools.product((0.8, 1.2), repeat=3))
    grids = []
    robots = []
    for i2, jw, ice in corners:
        robot = P._replace(I_pitch=P.I_pitch * i2, J_wheel=P.J_wheel * jw)
        cases, data, ctrl = reproduce.grid(robot, ICE_SCENARIOS, ice_scale=ice)
        grids.append((data, ctrl))
        robots.append(robot)
    data = stack([g[0] for g in grids])
    ctrl = stack([g[1] for g in grids])
    robots = stack(robots)
    run = jax.jit(jax.vmap(lambda r, d, c: jax.vmap(outcome)(reproduce.simulate_grid(r, d, c))))
    out = run(robots, data, ctrl)
    fell = np.asarray(out.fell)
    pid_survives = set()
    for k, corner in enumerate(corners):
        got = dict(zip(cases, fell[k]))
        for name in ICE_SCENARIOS:  # robust: the proposed controller never falls
            assert not got[(name, "proposed")], (corner, name)
        for name in ("acceleration", "deceleration"):
            if not got[(name, "pid")]:
                pid_survives.add((corner, name))
    # Not robust (documented in the README): with a lighter pendulum (I₂ −20 %) and heavier wheels
    # (J_W +20 %) the reference step needs less traction than the ice's static friction gives, so
    # PID does not slip and survives too. In the other six corners PID falls in both scenarios.
    assert pid_survives == {((0.8, 1.2, ice), name) for ice in (0.8, 1.2)
                            for name in ("acceleration", "deceleration")}


def test_unknown_scenario_and_malformed_files(tmp_path):
    with pytest.raises(ValueError, match="unknown scenario"):
        paper_scenario("icy_hill", P)
    from twipjax.dynamics.params import robot_from_dict
    from twipjax.jsonio import read_json

    bad = tmp_path / "robot.json"
    bad.write_text('{"schema": "twipjax.robot", "version": 1, "params": {')
    with pytest.raises(ValueError, match="malformed JSON"):
        read_json(bad)
    with pytest.raises(ValueError, match="expected a JSON object"):
        robot_from_dict([1, 2, 3])


def test_ice_sweep_builds_the_paper_layout_at_each_friction():
    ctrls = [paper_controller("pid"), paper_controller("proposed")]
    cases, data, ctrl = reproduce.ice_sweep(paper_robot(), "acceleration", ctrls, [0.05, 0.2])
    assert cases == [(0.05, 0), (0.05, 1), (0.2, 0), (0.2, 1)]
    np.testing.assert_allclose(np.asarray(data.surface.patch_mu_k[:, 0]), [0.05, 0.05, 0.2, 0.2])
    np.testing.assert_allclose(np.asarray(data.surface.patch_mu_s[:, 0]), [0.1, 0.1, 0.4, 0.4])
    np.testing.assert_allclose(np.asarray(data.surface.patch_x_start[:, 0]), 1.0)  # the paper's ice
    assert np.asarray(ctrl.mode).tolist() == [0, 2, 0, 2]
