import json
import math
import subprocess
import sys

import c_harness
import jax
import numpy as np
import pytest

from twipjax.control.controller import paper_controller
from twipjax.control.frozen import FrozenConfig, FrozenController, config_from_params
from twipjax.dynamics.params import paper_robot

P = paper_robot()
# JAX vs the Python runtime on the paper grid: measured 2.8e-14 N·m (C vs Python: bit-equal)
EQUIV_RTOL = 1e-12  # relative, float64
EQUIV_ATOL = 3e-13  # N·m, for torques that cross zero


def recorded_sequences(paper_grid_run):
    """Per (scenario, controller): inputs (n, 11) and the JAX exact controller's torques (n, 2)."""
    cases, data, traj = paper_grid_run
    out = []
    for i, (name, mode) in enumerate(cases):
        m = jax.tree.map(lambda x: np.asarray(x[i]), traj.measurement)
        fell = np.asarray(traj.fallen[i])
        n = int(np.argmax(fell)) if fell.any() else len(fell)  # up to the fall
        inputs = np.column_stack([
            np.asarray(traj.v_ref[i]), np.asarray(traj.yaw_rate_ref[i]), m.encoder[:, 0],
            m.encoder[:, 1], m.pitch, m.pitch_rate, m.yaw_rate, m.imu_acc[:, 0], m.imu_acc[:, 1],
            m.motor_torque[:, 0], m.motor_torque[:, 1]])[:n]
        rates = np.asarray(data.initial_state.qd[i, 5:7])
        out.append((name, mode, inputs, np.asarray(traj.torque[i])[:n], rates))
    return out


def run_python(mode, inputs, rates):
    ctrl = FrozenController.paper(mode)
    ctrl.reset(*rates)
    return np.array([ctrl.step(*row) for row in inputs])


def test_importing_the_runtime_does_not_import_jax():
    code = ("import sys, twipjax.control.frozen as f; c = f.FrozenController.paper(); "
            "c.step(*[0.0] * 8 + [-9.81, 0.0, 0.0]); assert 'jax' not in sys.modules, 'jax imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_equivalent_to_the_jax_exact_controller(paper_grid_run):
    for name, mode, inputs, torques, rates in recorded_sequences(paper_grid_run):
        got = run_python(mode, inputs, rates)
        np.testing.assert_allclose(got, torques, rtol=EQUIV_RTOL, atol=EQUIV_ATOL,
                                   err_msg=f"{name}/{mode}")
        assert len(inputs) > 3000


def test_c_port_matches_the_python_runtime(paper_grid_run, tmp_path):
    binaries = {mode: c_harness.compile_controller(FrozenController.paper(mode).config,
                                                   tmp_path / mode)
                for mode in ("pid", "mtte", "proposed")}
    for name, mode, inputs, _, rates in recorded_sequences(paper_grid_run):
        c_torques, faults = c_harness.run_binary(binaries[mode], inputs, rates)
        assert c_torques.shape == (len(inputs), 2)
        assert not faults.any()
        np.testing.assert_allclose(c_torques, run_python(mode, inputs, rates), rtol=EQUIV_RTOL,
                                   atol=EQUIV_ATOL, err_msg=f"{name}/{mode}")


def test_save_load_round_trip(tmp_path):
    ctrl = FrozenController.from_dict(config_from_params(
        paper_controller("mtte"), {"source": "test", "seed": 3, "loss": 0.25}).to_dict())
    path = ctrl.save(tmp_path / "frozen_controller.json")
    doc = json.loads(path.read_text())
    assert doc["schema"] == "twipjax.frozen_controller" and doc["version"] == 3
    assert doc["provenance"]["seed"] == 3 and doc["mode"] == "mtte"
    again = FrozenController.load(path)
    assert again.config == ctrl.config
    assert [p.name for p in tmp_path.iterdir()] == ["frozen_controller.json"]  # no temp left


def _doc():
    return FrozenController.paper().config.to_dict()


@pytest.mark.parametrize("mutate,field", [
    (lambda d: d.update(version=4), "version"),
    (lambda d: d["signal_processing"].update(wheel_rate_source="magic"),
     "signal_processing.wheel_rate_source"),
    (lambda d: d["signal_processing"].update(encoder_period_rad=-1.0),
     "signal_processing.encoder_period_rad"),
    (lambda d: d["signal_processing"].pop("encoder_period_rad"), "signal_processing.encoder_period_rad"),
    (lambda d: d.pop("switching"), "switching"),
    (lambda d: d["switching"].update(release_ratio=0.0), "switching.release_ratio"),
    (lambda d: d["switching"].update(release_ratio=1.2), "switching.release_ratio"),
    (lambda d: d["switching"].update(blend_width=-0.1), "switching.blend_width"),
    (lambda d: d["switching"].update(friction_gain=math.inf), "switching.friction_gain"),
    (lambda d: d["switching"].update(friction_time_constant_s=0.0),
     "switching.friction_time_constant_s"),
    (lambda d: d["switching"].update(hysteresis=True), "switching.hysteresis"),
    (lambda d: d["robot"].pop("g"), "robot.g"),
    (lambda d: d.update(schema="twipjax.robot"), "schema"),
    (lambda d: d["gains"].pop("K_P_v"), "gains.K_P_v"),
    (lambda d: d["gains"].update(K_P_theta=120.0), "gains.K_P_theta"),
    (lambda d: d["gains"].update(K_D_theta="fast"), "gains.K_D_theta"),
    (lambda d: d["gains"].update(K_I_v=math.nan), "gains.K_I_v"),
    (lambda d: d.update(eta_threshold=0.0), "eta_threshold"),
    (lambda d: d.update(eta_threshold=-0.1), "eta_threshold"),
    (lambda d: d.update(alpha=1.5), "alpha"),
    (lambda d: d["robot"].pop("J_wheel"), "robot.J_wheel"),
    (lambda d: d["robot"].update(r=-0.1), "robot.r"),
    (lambda d: d.update(mode="fuzzy"), "mode"),
    (lambda d: d.pop("signal_processing"), "signal_processing"),
    (lambda d: d.update(colour="red"), "colour"),
])
def test_load_rejects_bad_files_naming_the_field(tmp_path, mutate, field):
    doc = _doc()
    mutate(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))  # json.dumps writes NaN as a literal, which must be refused
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        FrozenController.load(path)


def test_version_1_files_load_as_the_plain_switch(tmp_path):
    doc = _doc()
    doc["version"] = 1
    doc.pop("switching")
    doc["robot"].pop("g")
    for k in ("wheel_rate_source", "encoder_period_rad"):
        doc["signal_processing"].pop(k)
    old = FrozenController.from_dict(doc)
    assert old.config.switching == FrozenController.paper().config.switching
    assert old.config.robot["g"] == 9.81
    assert old.config.wheel_rate_source == "pitch_difference"  # the law v1 files were frozen with
    doc["switching"] = _doc()["switching"]  # a v2 section in a v1 file is refused
    with pytest.raises(ValueError, match="switching"):
        FrozenController.from_dict(doc)


def test_faults_latch_zero_torque_until_reset():
    ctrl = FrozenController.paper()
    upright = [0.5, 0.0, 0.0, 0.0, 0.02, 0.0, 0.0, 0.0, -9.81, 0.0, 0.0]
    assert ctrl.step(*upright) != (0.0, 0.0)
    bad = list(upright)
    bad[5] = math.nan
    assert ctrl.step(*bad) == (0.0, 0.0) and ctrl.last_info["fault"] == "non-finite input"
    assert ctrl.step(*upright) == (0.0, 0.0)  # latched
    ctrl.reset()
    assert ctrl.step(*upright) != (0.0, 0.0)
    jump = list(upright)
    jump[2] = 1.0  # 1 rad in 1 ms: 1000 rad/s, beyond any real wheel
    assert ctrl.step(*jump) == (0.0, 0.0) and ctrl.last_info["fault"] == "encoder jump"
    ctrl.reset()
    over = list(upright)
    over[4] = math.radians(51.0)
    assert ctrl.step(*over) == (0.0, 0.0) and "fall angle" in ctrl.last_info["fault"]


def test_zero_wheel_speed_is_harmless():
    ctrl = FrozenController.paper()
    for _ in range(50):  # wheels exactly still: ω = 0 and ω̇ = 0 every period
        tl, tr = ctrl.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.81, 0.0, 0.0)
        assert math.isfinite(tl) and math.isfinite(tr)
    assert ctrl.last_info["fault"] is None and ctrl.last_info["eta"] == (0.0, 0.0)


def test_frozen_config_defaults_match_the_jax_controller():
    a = FrozenController.paper("proposed").config
    b = config_from_params(paper_controller("proposed"), {"source": "paper defaults"})
    assert a.gains == b.gains and a.yaw_gains == b.yaw_gains and a.robot == b.robot
    assert (a.eta_threshold, a.alpha, a.mtt_slew_rate, a.dt) == (b.eta_threshold, b.alpha,
                                                                 b.mtt_slew_rate, b.dt)
    FrozenConfig.from_dict(a.to_dict())


def test_version_2_files_keep_their_pitch_difference_law():
    doc = _doc()
    doc["version"] = 2
    with pytest.raises(ValueError, match=r"signal_processing\.encoder_period_rad': unknown"):
        FrozenController.from_dict(doc)  # a v3 field in a v2 file is refused
    for k in ("wheel_rate_source", "encoder_period_rad"):
        doc["signal_processing"].pop(k)
    old = FrozenController.from_dict(doc)
    assert old.config.wheel_rate_source == "pitch_difference"
    assert FrozenController.paper().config.wheel_rate_source == "gyro"  # the new default
    # The two laws differ exactly by how the pitch reaches ω: feed a pitch that moves while the
    # gyro reads 0. The gyro law sees no wheel motion; the pitch-difference law sees Δθ / dt.
    new = FrozenController.paper()
    for ctrl in (old, new):
        ctrl.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.81, 0.0, 0.0)
        ctrl.step(0.0, 0.0, 0.0, 0.0, 0.001, 0.0, 0.0, 0.0, -9.81, 0.0, 0.0)
    assert new.last_info["v_wheel"] == 0.0
    assert old.last_info["v_wheel"] == pytest.approx(P.r * 0.001 / 1e-3, rel=1e-12)
