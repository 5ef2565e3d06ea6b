import json
import math
import subprocess
import sys

import c_harness
import jax
import numpy as np
import pytest

from twipjax.control.controller import paper_controller
from twipjax.control.frozen import FAULT_CODES, FrozenConfig, FrozenController, config_from_params
from twipjax.dynamics.params import paper_robot

P = paper_robot()
# JAX vs the Python runtime on the paper grid: measured 2.8e-14 N·m (C vs Python: bit-equal)
EQUIV_RTOL = 1e-12  # relative, float64
EQUIV_ATOL = 3e-13  # N·m, for torques that cross zero


def recorded_sequences(paper_grid_run):
    """Per (scenario, controller): inputs (n, 11), the JAX exact controller's torques (n, 2), the
    initial wheel rates and the plant's wheel rates (n, 2), up to the fall."""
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
        out.append((name, mode, inputs, np.asarray(traj.torque[i])[:n], rates,
                    np.asarray(traj.wheel_rate[i])[:n]))
    return out


def run_python(mode, inputs, rates):
    ctrl = FrozenController.paper(mode)
    ctrl.reset(*rates)
    torques, faults = [], []
    for row in inputs:
        torques.append(ctrl.step(*row))
        faults.append(ctrl.fault)
    return np.array(torques), faults


def before_the_speed_guard(faults, wheel_rates, name):
    """Periods before the runtime's first fault. On the paper grid only the encoder-jump guard
    may trip, and only where the JAX plant's wheel spins beyond ``max_wheel_speed_rad_s`` (the
    JAX law has no such guard): PID's spinning wheel on the acceleration ice, in its last periods
    before the fall, since the robot's pitch inertia is computed from its box (0.3557 kg·m²)."""
    k = next((j for j, f in enumerate(faults) if f is not None), len(faults))
    if k < len(faults):
        assert faults[k] == "encoder jump", (name, k, faults[k])
        limit = FrozenController.paper().config.max_wheel_speed
        assert np.max(np.abs(wheel_rates[max(k - 2, 0):k + 1])) > 0.95 * limit, name
    return k


def test_importing_the_runtime_does_not_import_jax():
    code = ("import sys, twipjax.control.frozen as f; c = f.FrozenController.paper(); "
            "c.step(*[0.0] * 8 + [-9.81, 0.0, 0.0]); assert 'jax' not in sys.modules, 'jax imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_equivalent_to_the_jax_exact_controller(paper_grid_run):
    for name, mode, inputs, torques, rates, wheel in recorded_sequences(paper_grid_run):
        got, faults = run_python(mode, inputs, rates)
        k = before_the_speed_guard(faults, wheel, f"{name}/{mode}")
        np.testing.assert_allclose(got[:k], torques[:k], rtol=EQUIV_RTOL, atol=EQUIV_ATOL,
                                   err_msg=f"{name}/{mode}")
        assert k > 3000


def test_c_port_matches_the_python_runtime(paper_grid_run, tmp_path):
    binaries = {mode: c_harness.compile_controller(FrozenController.paper(mode).config,
                                                   tmp_path / mode)
                for mode in ("pid", "mtte", "proposed")}
    for name, mode, inputs, _, rates, _ in recorded_sequences(paper_grid_run):
        c_torques, faults = c_harness.run_binary(binaries[mode], inputs, rates)
        assert c_torques.shape == (len(inputs), 2)
        py, py_faults = run_python(mode, inputs, rates)
        assert faults.tolist() == [0 if f is None else FAULT_CODES[f] for f in py_faults], name
        np.testing.assert_allclose(c_torques, py, rtol=EQUIV_RTOL, atol=EQUIV_ATOL,
                                   err_msg=f"{name}/{mode}")


def test_save_load_round_trip(tmp_path):
    ctrl = FrozenController.from_dict(config_from_params(
        paper_controller("mtte"), {"source": "test", "seed": 3, "loss": 0.25}).to_dict())
    path = ctrl.save(tmp_path / "frozen_controller.json")
    doc = json.loads(path.read_text())
    assert doc["schema"] == "twipjax.frozen_controller" and doc["version"] == 4
    assert doc["gain_schedule"] is None
    assert doc["provenance"]["seed"] == 3 and doc["mode"] == "mtte"
    again = FrozenController.load(path)
    assert again.config == ctrl.config
    assert [p.name for p in tmp_path.iterdir()] == ["frozen_controller.json"]  # no temp left


def _doc():
    return FrozenController.paper().config.to_dict()


@pytest.mark.parametrize("mutate,field", [
    (lambda d: d.update(version=5), "version"),
    (lambda d: d.pop("gain_schedule"), "gain_schedule"),
    (lambda d: d.update(gain_schedule=[]), "gain_schedule"),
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
    doc.pop("gain_schedule")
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
    doc.pop("gain_schedule")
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


def test_version_3_files_load_as_constant_gains():
    doc = _doc()
    doc["version"] = 3
    with pytest.raises(ValueError, match="'gain_schedule': unknown"):
        FrozenController.from_dict(doc)  # a v4 field in a v3 file is refused
    doc.pop("gain_schedule")
    old = FrozenController.from_dict(doc)
    assert old.config == FrozenController.paper().config  # the same law, now written as v4
    assert old.config.to_dict()["version"] == 4


# -- gain schedules (schema v4) ------------------------------------------------------------------
# A 3 x 4 schedule with every knot different (gains x U(0.8, 1.2) of the paper's, eta* in
# [0.08, 0.14]) on a longitudinal closed loop that crosses speed and friction knots.
SPEED_KNOTS = np.array([0.0, 0.7, 1.2])
FRICTION_KNOTS = np.array([0.0, 0.02, 0.05, 0.2])
# JAX vs the Python runtime on the scheduled closed loop: measured 7.1e-14 N·m; C vs Python: bit
# for bit
SCHEDULE_ATOL = 6e-13  # N·m


def scheduled_controller(mode="proposed"):
    from twipjax.control.schedule import GainSchedule

    rng = np.random.default_rng(17)
    base = paper_controller(mode)
    shape = (len(SPEED_KNOTS), len(FRICTION_KNOTS))
    return base._replace(schedule=GainSchedule(
        SPEED_KNOTS, FRICTION_KNOTS, np.asarray(base.gains) * rng.uniform(0.8, 1.2, shape + (4,)),
        rng.uniform(0.08, 0.14, shape)))


@pytest.fixture(scope="module")
def scheduled_run():
    """pid, mtte and proposed with the schedule, onto slippery ice: (controllers, inputs (3, n,
    11), JAX torques (3, n, 2), initial wheel rates, JAX trajectory)."""
    import jax.numpy as jnp

    from twipjax import sim
    from twipjax.control.controller import Reference
    from twipjax.dynamics import longitudinal as lon
    from twipjax.dynamics.surface import Patch, make_surface
    from twipjax.scenarios import stack

    n = 2000
    ref = Reference(jnp.where(jnp.arange(n) < 300, 0.5, 1.5), jnp.zeros(n))
    surface = make_surface([Patch(0.3, 100.0, 0.05, 0.03)])
    ctrls = [scheduled_controller(m) for m in ("pid", "mtte", "proposed")]
    traj = jax.jit(jax.vmap(lambda c: sim.simulate("longitudinal", lon.rolling_state(P, v=0.5),
                                                   ref, P, surface, c)))(stack(ctrls))
    m = jax.tree.map(np.asarray, traj.measurement)
    inputs = np.concatenate([
        np.asarray(traj.v_ref)[..., None], np.asarray(traj.yaw_rate_ref)[..., None], m.encoder,
        m.pitch[..., None], m.pitch_rate[..., None], m.yaw_rate[..., None], m.imu_acc,
        m.motor_torque], axis=-1)
    rate = 0.5 / P.r
    return ctrls, inputs, np.asarray(traj.torque), (rate, rate), traj


def test_scheduled_runtime_and_c_match_jax_on_a_closed_loop(scheduled_run, tmp_path):
    ctrls, inputs, torques, rates, traj = scheduled_run
    fallen = np.asarray(traj.fallen)
    assert not fallen[2].any() and fallen[:2].any(axis=1).all()  # pid and mtte fall on the ice
    v = np.asarray(traj.info.v_wheel)[2]
    mu = np.asarray(traj.info.friction_estimate)[2]
    # the loop crosses interior knots on both axes and leaves the friction range's top
    assert v.min() < 0.7 < v.max() and v.max() > 1.2
    assert mu.min() < 0.02 and mu.max() > 0.05
    assert float(np.max(np.asarray(traj.info.limiter)[2])) == 1.0  # proposed: the switch engaged
    worst = 0.0
    for k, ctrl in enumerate(ctrls):
        config = FrozenController.from_dict(json.loads(json.dumps(
            config_from_params(ctrl).to_dict()))).config  # through JSON text
        n = int(np.argmax(fallen[k])) if fallen[k].any() else fallen.shape[1]  # up to the fall
        assert n > 500
        py = FrozenController(config)
        py.reset(*rates)
        got = np.array([py.step(*row) for row in inputs[k, :n]])
        worst = max(worst, float(np.max(np.abs(got - torques[k, :n]))))
        np.testing.assert_allclose(got, torques[k, :n], rtol=0, atol=SCHEDULE_ATOL,
                                   err_msg=config.mode)
        c_torques, faults = c_harness.run_c(config, inputs[k, :n], rates, tmp_path / config.mode)
        assert not faults.any()
        np.testing.assert_array_equal(c_torques, got)  # the same float operations
    print(f"JAX vs Python, scheduled: {worst:.2e} N·m")



def test_c_port_with_the_adaptive_threshold_and_the_float_scheduled_build(scheduled_run, tmp_path):
    """The scheduled proposed controller with the adaptive threshold (k_mu, k_a > 0): the C port
    gives the Python runtime's torques bit for bit; the float build of the scheduled header
    compiles clean (-Wconversion -Werror: every table entry is a TWIP_REAL literal) and stays
    within the float tolerance of the double one; the header's comment carries the provenance."""
    from twipjax.control.c_export import c_header

    ctrls, inputs, _, rates, _ = scheduled_run
    base = ctrls[2]
    ctrl = base._replace(switching=base.switching._replace(friction_gain=0.5, demand_gain=0.05))
    config = config_from_params(ctrl, provenance={"source": "adaptive-threshold test",
                                                  "git_commit": "0123abc", "seed": 7})
    header = c_header(config)
    assert "source: adaptive-threshold test" in header and "git commit: 0123abc" in header
    assert "seed: 7" in header and "gain schedule 3x4 over (V, mu)" in header
    n = 1500
    py = FrozenController(config)
    py.reset(*rates)
    got = np.array([py.step(*row) for row in inputs[2, :n]])
    c_torques, faults = c_harness.run_c(config, inputs[2, :n], rates, tmp_path / "double")
    assert not faults.any()
    np.testing.assert_array_equal(c_torques, got)
    f_torques, f_faults = c_harness.run_c(config, inputs[2, :n], rates, tmp_path / "float", real="float")
    assert not f_faults.any()
    np.testing.assert_allclose(f_torques, c_torques, rtol=0, atol=2e-3)

def test_scheduled_file_round_trip(tmp_path):
    from twipjax.control.controller import params_from_frozen

    ctrl = scheduled_controller()
    frozen = FrozenController(config_from_params(ctrl, {"source": "test"}))
    path = frozen.save(tmp_path / "scheduled.json")
    doc = json.loads(path.read_text())
    assert doc["version"] == 4 and set(doc["gains"]) == {"K_P_yaw", "K_I_yaw"}
    assert "eta_threshold" not in doc and len(doc["gain_schedule"]["K_P_v"]) == 3
    assert doc["gain_schedule"]["K_P_v"][2][1] == float(ctrl.schedule.gains[2, 1, 2])
    again = FrozenController.load(path)
    assert again.config == frozen.config
    back = params_from_frozen(again.config)
    for name in ("speed_knots", "friction_knots", "gains", "eta_threshold"):
        np.testing.assert_array_equal(getattr(back.schedule, name), getattr(ctrl.schedule, name))
    assert config_from_params(back, {"source": "test"}) == frozen.config


def test_interpolation_ports_agree_with_jax():
    """The runtime's float port (frozen.knot_cell, frozen.bilinear) against the JAX schedule at
    interior points, at every knot, on cell edges and clamped beyond both ends."""
    import jax.numpy as jnp

    from twipjax.control import frozen
    from twipjax.control.schedule import interpolate

    table = np.asarray(scheduled_controller().schedule.eta_threshold)
    rows = tuple(tuple(r) for r in table.tolist())
    vs = [-1.0, 0.0, 0.3, 0.7, np.nextafter(0.7, 0.0), 1.0, 1.2, 5.0]
    mus = [-0.5, 0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 3.0]
    grid = np.array([(v, mu) for v in vs for mu in mus])
    jx = np.asarray(jax.jit(jax.vmap(lambda v, mu: interpolate(
        jnp.asarray(table), SPEED_KNOTS, FRICTION_KNOTS, v, mu)))(grid[:, 0], grid[:, 1]))
    for (v, mu), want in zip(grid.tolist(), jx.tolist()):
        i, i1, tv = frozen.knot_cell(tuple(SPEED_KNOTS), v)
        j, j1, tm = frozen.knot_cell(tuple(FRICTION_KNOTS), mu)
        py = frozen.bilinear(rows, i, i1, j, j1, tv, tm)
        assert py == pytest.approx(want, rel=1e-15, abs=0), (v, mu, py, want)
    assert frozen.knot_cell(tuple(SPEED_KNOTS), 0.7) == (1, 2, 0.0)
    assert frozen.knot_cell(tuple(SPEED_KNOTS), 1.2) == (1, 2, 1.0)
    assert frozen.knot_cell((0.3,), 5.0) == (0, 0, 0.0)
    assert frozen.knot_cell(tuple(SPEED_KNOTS), math.nan)[:2] == (0, 1)  # NaN: cell 0, t = NaN


def _scheduled_doc():
    return config_from_params(scheduled_controller()).to_dict()


@pytest.mark.parametrize("mutate,field", [
    (lambda s: s.update(speed_knots_m_s=[0.0, 0.7, 0.7]), "gain_schedule.speed_knots_m_s"),
    (lambda s: s.update(speed_knots_m_s=[0.0, 1.2, 0.7]), "gain_schedule.speed_knots_m_s"),
    (lambda s: s.update(speed_knots_m_s=[0.0, math.nan, 0.7]), r"gain_schedule.speed_knots_m_s\[1\]"),
    (lambda s: s.update(speed_knots_m_s=[0.0, 0.5, 1e3]), r"gain_schedule.speed_knots_m_s\[2\]"),
    (lambda s: s.update(speed_knots_m_s=[]), "gain_schedule.speed_knots_m_s"),
    (lambda s: s.update(speed_knots_m_s=list(range(65))), "gain_schedule.speed_knots_m_s"),
    (lambda s: s.update(friction_knots=[-0.1, 0.02, 0.05, 0.2]), r"gain_schedule.friction_knots\[0\]"),
    (lambda s: s.update(friction_knots=[0.0, 0.02, 0.05]), "gain_schedule.K_P_theta"),
    (lambda s: s.update(friction_knots="0.1"), "gain_schedule.friction_knots"),
    (lambda s: s["K_P_v"][1].pop(), "gain_schedule.K_P_v"),
    (lambda s: s["K_I_v"].pop(), "gain_schedule.K_I_v"),
    (lambda s: s["K_D_theta"][2].__setitem__(3, 1.0), r"gain_schedule.K_D_theta\[2\]\[3\]"),
    (lambda s: s["K_P_theta"][0].__setitem__(0, True), r"gain_schedule.K_P_theta\[0\]\[0\]"),
    (lambda s: s["eta_threshold"][1].__setitem__(2, 0.0), r"gain_schedule.eta_threshold\[1\]\[2\]"),
    (lambda s: s["eta_threshold"].__setitem__(0, 0.1), "gain_schedule.eta_threshold"),
    (lambda s: s.pop("K_P_v"), "gain_schedule.K_P_v"),
    (lambda s: s.update(K_P_yaw=[[1.0]]), "gain_schedule.K_P_yaw"),
])
def test_schedule_loader_rejects_bad_tables_naming_the_field(mutate, field):
    doc = _scheduled_doc()
    mutate(doc["gain_schedule"])
    with pytest.raises(ValueError, match="field '" + field.replace(".", r"\.")):
        FrozenController.from_dict(doc)


def test_scheduled_files_hold_the_gains_only_in_the_tables():
    doc = _scheduled_doc()
    doc["gains"]["K_P_theta"] = -120.0
    with pytest.raises(ValueError, match=r"field 'gains\.K_P_theta': unknown"):
        FrozenController.from_dict(doc)
    doc = _scheduled_doc()
    doc["eta_threshold"] = 0.1
    with pytest.raises(ValueError, match="field 'eta_threshold': unknown"):
        FrozenController.from_dict(doc)
    doc = _scheduled_doc()
    doc["version"] = 3
    with pytest.raises(ValueError, match="gain_schedule"):
        FrozenController.from_dict(doc)
