"""The main job's realistic-sensor matrix and the sensor-tolerance study, run as scripts."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest
from experiment_scripts import load_script

from twipjax.optimize import sensor_tolerance as st

ROOT = Path(__file__).resolve().parents[1]


_load = load_script


@pytest.fixture(autouse=True)
def keep_x64():
    before = jax.config.jax_enable_x64
    yield
    jax.config.update("jax_enable_x64", before)


def test_cliff_interpolation():
    assert st.cliff([0, 1, 2, 3], [1.0, 0.9, 0.3, 0.0]) == (2.0, pytest.approx(1 + 0.4 / 0.6))
    assert st.cliff([0, 1], [1.0, 0.6]) == (None, None)
    assert st.cliff([0, 1], [0.2, 0.0]) == (0.0, 0.0)  # fails at the mildest level
    lvl, at = st.cliff([4096, 1024], [1.0, 0.0], "lower")
    assert lvl == 1024 and at == pytest.approx(2048.0)  # halfway in log counts
    with pytest.raises(ValueError, match="unknown sensor channel"):
        st.channel_sensors("magnetometer", 1.0)
    with pytest.raises(ValueError, match="level"):
        st.channel_sensors("pitch_noise", float("nan"))
    assert st.channel_sensors("delay", 2.0).encoder_delay == 2.0


@pytest.mark.slow
def test_sensor_tolerance_quick_run_and_resume(tmp_path, capsys):
    tol = _load("sensor_tolerance")
    out = tmp_path / "tol"
    tol.main(["--out", str(out), "--quick", "--trials", "8", "--no-figures"])
    doc = json.loads((out / "tolerance.json").read_text())
    assert doc["schema"] == "twipjax.sensor_tolerance" and doc["quick"]
    names = doc["controllers"]
    assert {"pid", "mtte", "proposed", "proposed/pitch_diff"} <= set(names)
    for channel, levels in st.QUICK_LEVELS.items():
        for name in names:
            c = doc["curves"][channel][name]
            assert c["levels"] == list(levels) and len(c["survival"]) == len(levels)
            for s, (lo, hi) in zip(c["survival"], c["wilson95"]):
                assert lo <= s <= hi
    # Physics: the robot-ready target (5 mrad pitch noise, 0.02 rad/s gyro noise, 1024 counts)
    # keeps the proposed law up with the gyro reconstruction, not with pitch differencing, and
    # pid falls on the paper's ice with perfect sensors already.
    target = doc["target"]["survival"]
    assert "tuned" in names  # experiments/frozen_tuned/default.json is picked up by default
    for profile in ("acceleration", "deceleration"):
        assert target["proposed"][profile]["survival"] >= 0.9
        assert target["tuned"][profile]["survival"] >= 0.9
        assert target["proposed/pitch_diff"][profile]["survival"] < 0.9
    assert doc["cliffs"]["pitch_noise"]["pid"]["first_failing_level"] == 0.0
    # 1024-count encoders alone make conventional MTTE fall (the paper's Case 2)
    assert doc["curves"]["encoder_cpr"]["mtte"]["survival"][-1] < 0.5
    assert doc["curves"]["encoder_cpr"]["proposed"]["survival"][-1] >= 0.9
    assert "cliff" in capsys.readouterr().out
    # A rerun resumes from partial.json: nothing is simulated again, the same numbers come out.
    before = (out / "tolerance.json").read_text()
    tol.main(["--out", str(out), "--quick", "--trials", "8", "--no-figures"])
    again = json.loads((out / "tolerance.json").read_text())
    assert again["curves"] == json.loads(before)["curves"]
    # ... but only a rerun of the same configuration: another seed (or robot, or controller)
    # must not pick up these cells; it is refused before anything is compiled.
    with pytest.raises(SystemExit, match="different configuration"):
        tol.main(["--out", str(out), "--quick", "--trials", "8", "--seed", "7", "--no-figures"])


@pytest.mark.slow
def test_main_job_realistic_matrix(tmp_path, capsys):
    rep = _load("reproduce_paper")
    out = tmp_path / "paper"
    rep.main(["--out", str(out), "--trials", "4", "--no-figures"])
    doc = json.loads((out / "outcomes.json").read_text())
    cells = doc["realistic"]
    assert len(cells) == 12 and len(doc["results"]) == 12
    for c in cells:
        assert set(c) == {"scenario", "controller", "trials", "survived", "survival",
                          "survival_ci95", "task_done", "task_rate", "task_ci95"}
        assert c["trials"] == 4 and c["survival"] == c["survived"] / 4
        lo, hi = c["survival_ci95"]
        assert 0 <= lo <= c["survival"] <= hi <= 1
        # the task is done upright: never more often than the robot survives
        assert c["task_done"] <= c["survived"] and c["task_rate"] == c["task_done"] / 4
        lo, hi = c["task_ci95"]
        assert 0 <= lo <= c["task_rate"] <= hi <= 1
    task = {(c["scenario"], c["controller"]): c["task_rate"] for c in cells}
    assert task[("acceleration", "proposed")] == 1.0  # it drives the 13 m through the ice
    assert task[("acceleration", "pid")] == task[("acceleration", "mtte")] == 0.0  # they fell
    ideal = {(r["scenario"], r["controller"]): r for r in doc["results"]}
    assert ideal[("acceleration", "proposed")]["task_done"]
    assert not ideal[("acceleration", "pid")]["task_done"]  # it fell at 3.7 s
    # 1 m/s for 3 s, then 2 m/s for 5 s (float32 sums of 8000 periods: 1e-3 covers their rounding)
    assert ideal[("acceleration", "proposed")]["ref_distance_m"] == pytest.approx(13.0, rel=1e-3)
    by = {(c["scenario"], c["controller"]): c["survival"] for c in cells}
    # the paper's matrix under realistic sensors: pid and mtte fall on the ice, proposed stays up
    for scenario in ("acceleration", "deceleration"):
        assert by[(scenario, "proposed")] == 1.0
        assert by[(scenario, "pid")] == 0.0 and by[(scenario, "mtte")] == 0.0
    # off the step, the gated attitude filter keeps pid up where the simple one topples it
    assert by[("step_down", "pid")] == 1.0
    ungated = {c["controller"]: c["survival"] for c in doc["realistic_ungated_attitude"]}
    assert set(ungated) == {"pid", "mtte", "proposed"} and ungated["pid"] == 0.0
    assert all(c["scenario"] == "step_down" and c["trials"] == 4
               for c in doc["realistic_ungated_attitude"])
    printed = capsys.readouterr().out
    assert "realistic sensors (4 seeded trials per cell)" in printed
    assert "step_down, simple attitude filter" in printed
    assert doc["configuration"]["realistic_sensors"]["counts_per_rev"] == 4096.0
    assert np.isfinite(doc["realistic_wall_time_s"])


@pytest.mark.slow
def test_a_fast_complementary_filter_topples_pid_off_the_step_and_the_gate_prevents_it():
    """During the 0.17 s flight off the step the accelerometer reads ~0 and at the landing it
    spikes. Perfect sensors but a 0.5 s complementary filter that trusts the accelerometer always:
    pid falls; with a 2 s filter, or the true pitch, it stays up (measured: max |θ| 13.1° and
    7.4°). With the accelerometer gated as ``realistic_sensors()`` does (no trust beyond
    | |f| − g | = 2 m/s²) the same 0.5 s filter keeps it up."""
    from twipjax.dynamics.params import paper_robot
    from twipjax.dynamics.sensors import IDEAL_SENSORS
    from twipjax.optimize import reproduce

    P = paper_robot()
    jax.config.update("jax_enable_x64", True)
    _, data, ctrl = reproduce.grid(P, scenarios=("step_down",), controllers=("pid",))
    run = jax.jit(lambda s: reproduce.simulate_grid_trials(P, data, ctrl, 1, s, 0))

    def fell(**sensors):
        return bool(np.asarray(run(IDEAL_SENSORS._replace(**sensors)).fell)[0, 0])

    assert {tau: fell(attitude_time_constant=tau) for tau in (0.0, 0.5, 2.0)} == \
        {0.0: False, 0.5: True, 2.0: False}
    assert not fell(attitude_time_constant=0.5, attitude_accel_gate=2.0)


def test_the_shipped_tuned_controller_loads_as_the_gyro_law():
    from twipjax.control.frozen import FrozenController

    ctrl = FrozenController.load(ROOT / "experiments" / "frozen_tuned" / "default.json")
    c = ctrl.config
    assert c.mode == "proposed" and c.wheel_rate_source == "gyro"
    assert c.dt == 1e-3 and c.encoder_period == 2 * np.pi  # exact, not float32 roundings
    assert c.provenance["source"].startswith("experiments/tune.py")
    assert c.eta_threshold > 0.1  # tuned later than the paper's switch (README: 0.297)
    ctrl.reset()
    for _ in range(10):  # upright at rest on a robot: finite, no fault
        tl, tr = ctrl.step(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, -c.robot["g"], 0.0, 0.0)
    assert ctrl.last_info["fault"] is None and abs(tl) < 1e-9 and abs(tr) < 1e-9
