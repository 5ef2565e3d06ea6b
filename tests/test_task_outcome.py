"""The task outcome (``sim.task_done``, ``Summary.task_done``): the run done upright.

By hand on short trajectories (distance, reference distance, the last second's speed error, each
bound), then in the studies: a fixed law with no parameters that balances and never drives
(tests/standstill_law.py) survives and scores 0 on the task in the paper's acceleration,
deceleration and one-wheel-ice scenarios, through the realistic matrix's grid, monte_carlo.py
and sensor_tolerance.py, while a law that drives does the task.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from experiment_scripts import load_script

from twipjax import sim
from twipjax.control.controller import paper_controller
from twipjax.control.interface import stack_params
from twipjax.control.lqr import LQR_TRACTION
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import realistic_sensors
from twipjax.optimize import monte_carlo as mc
from twipjax.optimize import reproduce
from twipjax.optimize.outcomes import outcome
from twipjax.scenarios import SCENARIOS, paper_scenario, stack

STANDSTILL = "standstill_law:STAND_STILL"
DT = 0.25  # s: 8 periods of 2 s; the task's window (the last 1 s) holds the last 4


def trajectory(v, v_ref, fallen=None):
    n = len(v)
    zeros = jnp.zeros(n)
    fallen = [False] * n if fallen is None else fallen
    return sim.Trajectory(
        t=DT * jnp.arange(1, n + 1), x=jnp.cumsum(DT * jnp.array(v)), y=zeros, yaw=zeros,
        v=jnp.array(v, float), pitch=zeros, yaw_rate=zeros, wheel_rate=jnp.zeros((n, 2)),
        slip=jnp.zeros((n, 2)), torque=jnp.zeros((n, 2)), normal_force=zeros,
        mu_k=jnp.zeros((n, 2)), v_ref=jnp.array(v_ref, float), yaw_rate_ref=zeros,
        fallen=jnp.array(fallen), info=None, measurement=None)


def test_distance_reference_and_the_last_seconds_error_by_hand():
    v = [0.0, 0.5, 1.0, 1.0, 1.2, 1.8, 2.0, 2.1]
    v_ref = [1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0]
    s = sim.summarize(trajectory(v, v_ref))
    assert float(s.distance) == pytest.approx(DT * sum(v), rel=1e-14)  # 2.4 m
    assert float(s.ref_distance) == pytest.approx(DT * sum(v_ref), rel=1e-14)  # 3.0 m
    # the last 1 s = the last 4 periods: errors -0.8, -0.2, 0, +0.1
    assert float(s.final_speed_error) == pytest.approx((-0.8 - 0.2 + 0.0 + 0.1) / 4, rel=1e-14)
    assert float(s.final_ref_speed) == 2.0  # the set-point over the last second
    assert bool(s.task_done)  # 2.4 >= 0.5 * 3.0 and |-0.225| <= 0.25 * 2
    o = outcome(trajectory(v, v_ref))
    assert bool(o.task_done) and float(o.distance_m) == float(s.distance)
    assert float(o.ref_distance_m) == float(s.ref_distance)
    assert float(o.final_speed_error_mps) == float(s.final_speed_error)
    assert float(o.final_ref_speed_mps) == float(s.final_ref_speed)


def test_each_bound_fails_the_task_alone():
    v_ref = [1.0] * 8
    tracks = [0.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    assert bool(sim.summarize(trajectory(tracks, v_ref)).task_done)
    # standing still: distance 0 < 0.5 × 2 m (and the last second's error is -1 m/s)
    s = sim.summarize(trajectory([0.0] * 8, v_ref))
    assert float(s.distance) == 0.0 and not bool(s.task_done)
    # far enough, but crawling at the end: mean error -0.3 m/s over the last second
    s = sim.summarize(trajectory([2.0, 2.0, 1.0, 1.0, 0.7, 0.7, 0.7, 0.7], v_ref))
    assert float(s.distance) >= 0.5 * float(s.ref_distance)
    assert float(s.final_speed_error) == pytest.approx(-0.3, rel=1e-12) and not bool(s.task_done)
    # not stopping when told to: V_ref = 0 for the last 1.5 s, V stays at 0.5 m/s
    s = sim.summarize(trajectory([1.0] * 2 + [0.5] * 6, [1.0] * 2 + [0.0] * 6))
    assert float(s.final_speed_error) == pytest.approx(0.5) and not bool(s.task_done)
    # a fall ends the task whatever the distance (the last period alive gives the error)
    s = sim.summarize(trajectory(tracks, v_ref, fallen=[False] * 4 + [True] * 4))
    assert bool(s.fell) and not bool(s.task_done)
    assert float(s.final_speed_error) == pytest.approx(0.0)
    assert float(s.distance) == pytest.approx(DT * sum(tracks[:5]))  # the fall's period counts


def test_task_done_elementwise_edges():
    """Exactly at each bound the task is done; just past it, not; a reverse reference asks for
    distance in its own direction; a zero reference asks only to balance; the speed bound is a
    quarter of the final set-point's speed, and 0.25 m/s below 1 m/s."""
    f = sim.TASK_DISTANCE_FRACTION
    no = jnp.zeros(8, bool)
    ref = jnp.array([4.0, 4.0, 4.0, -4.0, -4.0, 0.0, 8.0, 8.0])
    dist = jnp.array([f * 4.0, f * 4.0 - 1e-6, 4.0, -f * 4.0, f * 4.0, 0.0, 8.0, 8.0])
    v_end = jnp.array([0.4, 1.0, 1.0, -1.0, -1.0, 0.0, 2.0, 2.0])  # the final set-points
    err = jnp.array([0.25, 0.0, 0.25 + 1e-6, -0.25, 0.0, 0.0, -0.5, 0.5 + 1e-6])
    got = np.asarray(sim.task_done(no, no, dist, ref, err, v_end)).tolist()
    assert got == [True, False, False, True, False, True, True, False]
    np.testing.assert_allclose(sim.speed_tolerance(jnp.array([0.0, -0.5, 1.0, -2.0, 3.0])),
                               [0.25, 0.25, 0.25, 0.5, 0.75], rtol=1e-15)
    fell = jnp.array([True] + [False] * 7)
    assert not bool(sim.task_done(fell, no, dist, ref, err, v_end)[0])
    assert not bool(sim.task_done(no, ~no, dist, ref, err, v_end)[5])
    assert sim.task_definition() == {"window_s": 1.0, "distance_fraction": 0.5,
                                     "min_ref_distance_m": 1.0, "speed_fraction": 0.25,
                                     "speed_floor_mps": 1.0}


def test_a_reference_that_barely_moves_asks_only_to_balance():
    """Below 1 m of reference travel the progress bound does not apply: balancing in place and
    drifting a millimetre back does the task against a zero reference (and a 0.9 m one), while
    against 1 m the same 1 mm back does not."""
    no = jnp.zeros(3, bool)
    ref = jnp.array([0.0, 0.9, 1.0])
    dist = jnp.full(3, -1e-3)
    got = np.asarray(sim.task_done(no, no, dist, ref, jnp.zeros(3), jnp.zeros(3))).tolist()
    assert got == [True, True, False]


def test_the_speed_bound_scales_with_the_final_set_point():
    """0.4 m/s fast at a 2 m/s set-point is within a quarter of it; the same at 1 m/s is not."""
    fast = [2.0] * 4 + [2.4] * 4
    s = sim.summarize(trajectory(fast, [2.0] * 8))
    assert float(s.final_ref_speed) == 2.0 and float(s.final_speed_error) == pytest.approx(0.4)
    assert bool(s.task_done)
    s = sim.summarize(trajectory([1.0] * 4 + [1.4] * 4, [1.0] * 8))
    assert float(s.final_ref_speed) == 1.0 and not bool(s.task_done)


@pytest.fixture(scope="module")
def realistic_grid():
    """The paper's four scenarios under realistic sensors, 2 trials a cell: the stand-still
    law (no parameters) and the LQR + traction law."""
    import standstill_law

    robot = paper_robot()
    cells = stack([paper_scenario(s, robot)[0] for s in SCENARIOS])
    out = {}
    for name, law in (("stand_still", standstill_law.STAND_STILL), ("lqr", LQR_TRACTION)):
        ctrl = stack_params(law, [law.params] * len(SCENARIOS))
        out[name] = jax.jit(lambda d, c: reproduce.simulate_grid_trials(
            robot, d, c, 2, realistic_sensors(), 0))(cells, ctrl)
    return out


def test_a_law_that_stands_still_survives_and_does_no_task(realistic_grid):
    s = realistic_grid["stand_still"]
    assert not np.asarray(s.fell).any() and not np.asarray(s.diverged).any()
    for i, name in enumerate(SCENARIOS):  # every scenario of §4 asks the robot to move
        assert not np.asarray(s.task_done[i]).any(), name
        assert np.all(np.abs(np.asarray(s.distance[i])) < 0.5 * np.asarray(s.ref_distance[i]))


def test_the_lqr_example_drives_under_realistic_sensors(realistic_grid):
    """Its slip estimate reads a low-passed wheel speed over a 0.5 m/s floor (control/lqr.py):
    with the raw one-period encoder difference over 1 mm/s its traction gate stayed shut and it
    travelled -0.2 m of the acceleration scenario's 13."""
    s = realistic_grid["lqr"]
    assert np.asarray(s.task_done).all()
    accel = SCENARIOS.index("acceleration")
    assert np.all(np.asarray(s.distance[accel]) > 10.0)


def test_a_fixed_law_runs_through_the_monte_carlo(tmp_path):
    """``Controller(init, step, params={})`` through ``monte_carlo.py --controller``: its
    outcome has one column, and it survives the paper's deceleration ice without the task.

    The sampled sensors' noise and biases are off (``noise_scale = bias_scale = 0``; the encoders
    stay quantised and delayed): with the study's attitude and accelerometer biases this law
    does not stand still, it wanders (measured: −4.4 to +4.6 m in 8 s, 10 of 32 samples then
    travel half the reference's 3 m)."""
    script = load_script("monte_carlo", "experiments_monte_carlo_task")
    before = jax.config.read("jax_enable_x64")
    try:
        script.main(["--out", str(tmp_path), "--samples", "32", "--scenario", "deceleration",
                     "--controllers", "", "--controller", STANDSTILL, "--no-figures",
                     "--seed", "5", "--set", "ice_mu_s=[0.2,0.2]", "--set",
                     "ice_mu_k_ratio=[0.5,0.5]", "--set", "noise_scale=[0,0]", "--set",
                     "bias_scale=[0,0]"])
    finally:
        jax.config.update("jax_enable_x64", before)
    summary = json.loads((tmp_path / "summary.json").read_text())
    entry = summary["controllers"]["stand_still"]
    assert entry["samples"] == 32 and entry["survived"] == 32
    assert entry["task_done"] == 0 and entry["task_wilson95"][0] == 0.0
    assert summary["config"]["task"] == sim.task_definition()
    assert summary["config"]["user_controllers"][0]["params"] == {}


def test_run_sample_gives_a_fixed_law_one_column():
    import standstill_law

    p, out = mc.run_sample(0, 0, mc.Distributions(), paper_robot(), standstill_law.STAND_STILL,
                           duration=0.05)
    assert np.shape(out.fell) == (1,) and np.shape(out.task_done) == (1,)


def test_a_fixed_law_runs_through_the_sensor_tolerance_study(tmp_path, monkeypatch):
    """Both paper profiles at one encoder level, 4 trials of 6 s: the stand-still law survives
    and never does the task (a task cliff at the mildest level), the proposed law drives."""
    script = load_script("sensor_tolerance", "experiments_sensor_tolerance_task")
    monkeypatch.setattr(script, "levels_of", lambda quick: {"encoder_cpr": (4096.0,)})
    monkeypatch.setattr(script, "controllers",
                        lambda robot, tuned: ({"proposed": paper_controller("proposed",
                                                                            model=robot)}, None))
    script.main(["--out", str(tmp_path), "--trials", "4", "--duration", "6", "--seed", "7",
                 "--no-figures", "--controller", STANDSTILL])
    doc = json.loads((tmp_path / "tolerance.json").read_text())
    curve = doc["curves"]["encoder_cpr"]["stand_still"]
    assert curve["survival"] == [1.0] and curve["task"] == [0.0]
    assert curve["task_wilson95"][0][0] == 0.0
    assert doc["task_cliffs"]["encoder_cpr"]["stand_still"]["first_failing_level"] == 4096.0
    assert doc["cliffs"]["encoder_cpr"]["stand_still"]["first_failing_level"] is None
    assert doc["curves"]["encoder_cpr"]["proposed"]["task"][0] > 0.5
    for profile in ("acceleration", "deceleration"):
        assert doc["target"]["survival"]["stand_still"][profile]["task_done"] == 0
    assert "Task done below 0.5" in (tmp_path / "cliffs.md").read_text()


def test_tuning_refuses_a_fixed_law_in_one_line(tmp_path):
    """Nothing to tune: ``tune.py --controller`` on a law with no parameters stops with one line
    naming the spec, before anything is compiled or written."""
    script = load_script("tune", "experiments_tune_task")
    with pytest.raises(SystemExit, match=r"standstill_law:STAND_STILL: the law has no parameters "
                                         r"to tune") as stop:
        script.main(["--out", str(tmp_path / "t"), "--controller", STANDSTILL, "--quick"])
    assert "\n" not in str(stop.value)
    assert not (tmp_path / "t" / "summary.json").exists()
