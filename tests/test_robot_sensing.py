"""Robot-ready sensing: the gyro wheel-rate reconstruction, encoder wraps, and the frozen law fed
the way a robot feeds it (realistic sensors), in JAX, the Python runtime and the C header."""

import math

import c_harness
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control.controller import (
    WHEEL_RATE_SOURCES,
    init_state,
    paper_controller,
    unwrap_increment,
    wheel_rate_estimate,
)
from twipjax.control.frozen import FrozenController, config_from_params
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import Measurement, realistic_sensors
from twipjax.scenarios import paper_scenario

P = paper_robot()
EQUIV = 2e-13  # N·m (relative and absolute); measured agreement 1.4e-14 (C vs Python: bit-equal)
SIMPLE_FILTER_SENSORS = realistic_sensors()._replace(attitude_accel_gate=0.0)


def run_c(config, inputs, rates, tmp_path, tag):
    return c_harness.run_c(config, inputs, rates, tmp_path / tag)


def run_python(config, inputs, rates):
    ctrl = FrozenController(config)
    ctrl.reset(*rates)
    torques, faults = [], []
    for row in inputs:
        torques.append(ctrl.step(*row))
        faults.append(ctrl.last_info["fault"])
    return np.array(torques), faults


def as_inputs(traj, i=None):
    pick = (lambda x: np.asarray(x)) if i is None else (lambda x: np.asarray(x[i]))
    m = jax.tree.map(pick, traj.measurement)
    return np.column_stack([
        pick(traj.v_ref), pick(traj.yaw_rate_ref), m.encoder[:, 0], m.encoder[:, 1], m.pitch,
        m.pitch_rate, m.yaw_rate, m.imu_acc[:, 0], m.imu_acc[:, 1], m.motor_torque[:, 0],
        m.motor_torque[:, 1]])


@pytest.fixture(scope="module")
def realistic_runs():
    """Paper acceleration on ice, realistic sensors (wrapping 4096-count encoders, CF pitch,
    noise, delays), proposed and mtte with both reconstructions, up to each fall. The attitude
    filter is the simple, ungated one: the attitude estimate is upstream of the controller, so
    the gate changes the sequence, not what is compared, and these are the sequences the
    tolerances and fault-free claims below were measured on."""
    data, _ = paper_scenario("acceleration", P, duration=5.0)
    cases = [(m, s) for m in ("proposed", "mtte") for s in WHEEL_RATE_SOURCES]
    out = []
    for mode, source in cases:
        ctrl = paper_controller(mode, wheel_rate_source=source)
        traj = jax.jit(lambda c: sim.simulate("full", data.initial_state, data.reference, P,
                                              data.surface, c, SIMPLE_FILTER_SENSORS,
                                              jax.random.PRNGKey(3)))(ctrl)
        fell = np.asarray(traj.fallen)
        n = int(np.argmax(fell)) if fell.any() else len(fell)
        out.append((mode, source, ctrl, as_inputs(traj)[:n], np.asarray(traj.torque)[:n],
                    np.asarray(data.initial_state.qd[5:7]), fell.any()))
    return out


def test_realistic_sequences_wrap_and_frozen_python_matches_jax(realistic_runs):
    for mode, source, ctrl, inputs, torques, rates, _ in realistic_runs:
        enc = inputs[:, 2:4]
        assert enc.min() >= 0 and enc.max() < 2 * np.pi  # the encoders really wrap ...
        assert (np.abs(np.diff(enc, axis=0)) > np.pi).any()  # ... during the run
        cfg = config_from_params(ctrl)
        assert cfg.wheel_rate_source == source
        got, faults = run_python(cfg, inputs, rates)
        assert all(f is None for f in faults), (mode, source, set(faults))  # a wrap never faults
        np.testing.assert_allclose(got, torques, rtol=EQUIV, atol=EQUIV, err_msg=f"{mode}/{source}")
        assert len(inputs) > 3000


def test_realistic_sequences_c_matches_python(realistic_runs, tmp_path):
    """The compiled header, and its AddressSanitizer + UndefinedBehaviorSanitizer build (which
    aborts at any report), reproduce the Python runtime on the realistic runs."""
    for mode, source, ctrl, inputs, _, rates, _ in realistic_runs:
        cfg = config_from_params(ctrl)
        c_torques, c_faults = run_c(cfg, inputs, rates, tmp_path, f"{mode}_{source}")
        assert not c_faults.any()
        np.testing.assert_allclose(c_torques, run_python(cfg, inputs, rates)[0], rtol=EQUIV,
                                   atol=EQUIV, err_msg=f"{mode}/{source}")
        asan_torques, asan_faults = c_harness.run_c(cfg, inputs, rates,
                                                    tmp_path / f"{mode}_{source}_asan", sanitize=True)
        np.testing.assert_array_equal(asan_torques, c_torques)
        np.testing.assert_array_equal(asan_faults, c_faults)


def test_the_sanitized_build_reports_a_planted_out_of_bounds_read(tmp_path):
    """The sanitizer runs can fail: a header with its overflow check reading one element past
    its array aborts with the sanitizers' report (UBSan's bounds check fires first), which the
    harness turns into a failure."""
    cfg = config_from_params(paper_controller("proposed"))
    header = c_harness.c_header(cfg)
    planted = header.replace("for (i = 0; i < 26; ++i) {", "for (i = 0; i < 27; ++i) {")
    assert planted != header
    binary = c_harness.compile_harness(tmp_path / "planted", planted, sanitize=True)
    inputs = np.array([[0.0, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, -P.g, 0.0, 0.0]] * 3)
    with pytest.raises(AssertionError, match="index 26 out of bounds|AddressSanitizer"):
        c_harness.run_binary(binary, inputs, (0.0, 0.0), env=c_harness.sanitizer_env())
    torques, faults = c_harness.run_binary(c_harness.compile_harness(tmp_path / "clean", header,
                                                                     sanitize=True),
                                           inputs, (0.0, 0.0), env=c_harness.sanitizer_env())
    assert not faults.any() and np.all(torques > 0)  # leaning forward: drive forward


def test_gyro_reconstruction_keeps_the_proposed_law_up_under_realistic_sensors(realistic_runs):
    """The robot-ready claim on one realistic run: the gyro law survives the paper's acceleration
    ice; mtte falls (4096-count encoders decide it, as the tolerance study measures)."""
    fell = {(m, s): f for m, s, *_, f in realistic_runs}
    assert not fell[("proposed", "gyro")]
    assert fell[("mtte", "gyro")]


def _rolling_inputs(speed, period, cpr, n=400):
    """A robot rolling at ``speed`` rad/s with a pitch wobble; the encoder (relative to the body,
    quantised) starts 0.5 rad before its wrap. Returns (wrapped inputs, unwrapped inputs)."""
    t = np.arange(n) * 1e-3
    pitch = 0.02 * np.sin(2 * np.pi * 1.5 * t)
    pitch_rate = 0.02 * 2 * np.pi * 1.5 * np.cos(2 * np.pi * 1.5 * t)
    step = 2 * np.pi / cpr
    rel = np.round((speed * t - pitch + period - 0.5) / step) * step
    rows = []
    for enc in (np.mod(rel, period), rel):
        rows.append(np.column_stack([np.full(n, 1.5), np.zeros(n), enc, enc, pitch, pitch_rate,
                                     np.zeros(n), np.zeros(n), np.full(n, -P.g), np.zeros(n),
                                     np.zeros(n)]))
    return rows


@pytest.mark.parametrize("period,cpr", [(2 * np.pi, 4096), (65536 * 2 * np.pi / 1000, 1000)])
def test_a_wrap_never_faults_and_changes_nothing(period, cpr, tmp_path):
    """An absolute encoder (wraps every revolution) and a 16-bit counter at 1000 counts/rev
    (wraps every 65.536 revolutions): the wrapped sequence gives the unwrapped one's torques."""
    speed = 12.0
    wrapped, unwrapped = _rolling_inputs(speed, period, cpr)
    assert (np.abs(np.diff(wrapped[:, 2])) > period / 2).any()
    cfg = config_from_params(paper_controller("proposed", encoder_period=period))
    rates = (speed, speed)
    a, fa = run_python(cfg, wrapped, rates)
    b, fb = run_python(cfg, unwrapped, rates)
    assert all(f is None for f in fa + fb)
    np.testing.assert_allclose(a, b, rtol=EQUIV, atol=EQUIV)  # measured bit-equal
    c, fc = run_c(cfg, wrapped, rates, tmp_path, "wrap")
    assert not fc.any()
    np.testing.assert_allclose(c, a, rtol=EQUIV, atol=EQUIV)
    # Without unwrapping (period 0) the same wrap is an encoder jump: the fault is real.
    raw = config_from_params(paper_controller("proposed", encoder_period=0.0))
    _, faults = run_python(raw, wrapped, rates)
    assert "encoder jump" in faults


def test_jax_reconstruction_and_unwrap():
    """ω from the gyro ignores a moving pitch angle; pitch-differencing reads it as wheel motion;
    the unwrap maps a 2π jump back and leaves small increments bit for bit."""
    assert float(unwrap_increment(2 * np.pi - 0.01, 2 * np.pi)) == pytest.approx(-0.01, abs=1e-12)
    assert float(unwrap_increment(0.01 - 2 * np.pi, 2 * np.pi)) == pytest.approx(0.01, abs=1e-12)
    assert float(unwrap_increment(0.123, 2 * np.pi)) == 0.123
    assert float(unwrap_increment(7.0, 0.0)) == 7.0
    assert float(jax.grad(lambda d: unwrap_increment(d, 2 * np.pi))(6.0)) == 1.0
    m0 = Measurement(imu_acc=jnp.array([0.0, -P.g]), pitch=jnp.zeros(()), pitch_rate=jnp.zeros(()),
                     yaw_rate=jnp.zeros(()), encoder=jnp.zeros(2), motor_torque=jnp.zeros(2))
    for source, expect in (("gyro", 0.5), ("pitch_difference", 0.5 + 0.003 / 1e-3)):
        c = paper_controller("proposed", wheel_rate_source=source)
        st = init_state(m0, c)
        # encoder +0.5 mrad, pitch +3 mrad, gyro 0: only pitch-differencing sees the pitch step
        w = wheel_rate_estimate(jnp.full(2, 5e-4), 0.003, 0.0, st, c)
        np.testing.assert_allclose(w, expect, rtol=1e-12)
    # the first period reconstructs the known initial wheel rate with either source
    for source in WHEEL_RATE_SOURCES:
        c = paper_controller("proposed", wheel_rate_source=source)
        m = m0._replace(pitch_rate=jnp.asarray(0.7), pitch=jnp.asarray(0.05))
        st = init_state(m, c, wheel_rate=(3.0, -2.0))
        w = wheel_rate_estimate(m.encoder, m.pitch, m.pitch_rate, st, c)
        np.testing.assert_allclose(w, [3.0, -2.0], rtol=1e-12)


def test_bad_reconstruction_settings_are_refused():
    with pytest.raises(ValueError, match="wheel_rate_source"):
        paper_controller("proposed", wheel_rate_source="optical flow")
    with pytest.raises(ValueError, match="encoder_period"):
        paper_controller("proposed", encoder_period=-1.0)
    with pytest.raises(ValueError, match="encoder_period"):
        paper_controller("proposed", encoder_period=math.nan)


def test_estimator_gradients_switch_changes_reverse_mode_only():
    """``estimator_gradients = 0`` treats ω̇, θ̈, V̇ as measured constants in reverse mode: the
    forward law is bit-identical, the gradient w.r.t. the plant state differs."""
    data, _ = paper_scenario("acceleration", P, duration=0.6)
    sens = realistic_sensors()

    def final_pitch(scale, keep):  # keep traced: both settings run one compiled program
        c = paper_controller("proposed")._replace(estimator_gradients=keep)
        c = c._replace(gains=c.gains * scale)
        tr = sim.simulate("longitudinal", lon.rolling_state(P), data.reference, P, data.surface,
                          c, sens, jax.random.PRNGKey(0))
        return tr.pitch[-1], tr.torque

    forward = jax.jit(final_pitch)
    (p1, t1), (p0, t0) = (forward(1.0, k) for k in (1.0, 0.0))
    np.testing.assert_array_equal(np.asarray(t1), np.asarray(t0))  # same forward, bit for bit
    grad = jax.jit(jax.grad(lambda s, k: final_pitch(s, k)[0]))
    g1, g0 = (float(grad(1.0, k)) for k in (1.0, 0.0))
    assert np.isfinite(g1) and np.isfinite(g0) and g1 != g0
    with pytest.raises(ValueError, match="estimator_gradients"):
        paper_controller("proposed", estimator_gradients=0.5)
