"""The switch variants (plain, hysteresis, filtered, blend, friction-adaptive) and their metrics."""

import math
import subprocess

import c_harness
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control.c_export import c_header
from twipjax.control.controller import (
    Reference,
    SwitchingParams,
    limiter_gate,
    paper_controller,
    validate_controller,
)
from twipjax.control.frozen import FrozenController, config_from_params
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.surface import ICE, Patch, make_surface
from twipjax.optimize import monte_carlo as mc
from twipjax.optimize import switching as swm
from twipjax.scenarios import paper_scenario, reference_at, stack

P = paper_robot()
SETTINGS = {
    "plain": SwitchingParams(),
    "hysteresis": SwitchingParams(release_ratio=0.5),
    "filtered": SwitchingParams(indicator_time_constant=0.02),
    "blend": SwitchingParams(blend_width=0.1),
    "adaptive": SwitchingParams(friction_gain=0.4, demand_gain=0.3),
    "all": SwitchingParams(release_ratio=0.6, indicator_time_constant=0.003, blend_width=0.05,
                           friction_gain=0.2, demand_gain=0.1, friction_time_constant=0.02),
}


def test_gate_truth_table_exact():
    sw = SwitchingParams(release_ratio=0.5)
    gate, gates = 0.0, []
    for ind in (0.0, 0.2, 0.08, 0.04, 0.08, 0.11, 0.1):
        gate = float(limiter_gate(ind, 0.1, gate, sw, 0.0))
        gates.append(gate)
    # on above η*, hold in [ρη*, η*), off below ρη*; exactly at η* the gate is 0, as H(0) = 0
    assert gates == [0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0]
    plain = [float(limiter_gate(i, 0.1, 1.0, SwitchingParams(), 0.0)) for i in (0.05, 0.1, 0.15)]
    assert plain == [0.0, 0.0, 1.0]  # H(0) = 0, and the plain switch ignores its memory
    blend = [float(limiter_gate(i, 0.1, 0.0, SwitchingParams(blend_width=0.1), 0.0))
             for i in (0.05, 0.125, 0.15, 0.3)]
    np.testing.assert_allclose(blend, [0.0, 0.25, 0.5, 1.0], atol=1e-12)


def test_smooth_gate_converges_to_the_exact_recurrence():
    rng = np.random.default_rng(0)
    ind = jnp.asarray(np.abs(rng.normal(0.1, 0.06, 400)))
    sw = SwitchingParams(release_ratio=0.4, blend_width=0.05)

    def run(t):
        def body(g, i):
            g = limiter_gate(i, 0.1, g, sw, t)
            return g, g
        return jax.lax.scan(body, jnp.zeros(()), ind)[1]

    exact = run(0.0)
    errors = [float(jnp.mean(jnp.abs(run(t) - exact))) for t in (0.05, 5e-3, 5e-4, 5e-6)]
    assert all(a > b for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 1e-3
    g = jax.grad(lambda r: jnp.sum(jax.lax.scan(
        lambda gg, i: (limiter_gate(i, 0.1, gg, sw._replace(release_ratio=r), 0.01),) * 2,
        jnp.zeros(()), ind)[1]))(0.4)
    assert math.isfinite(float(g)) and float(g) != 0.0  # the release threshold can be tuned


@pytest.mark.parametrize("override,field", [
    ({"release_ratio": 0.0}, "release_ratio"), ({"release_ratio": 1.5}, "release_ratio"),
    ({"indicator_time_constant": -1e-3}, "indicator_time_constant"),
    ({"blend_width": float("nan")}, "blend_width"), ({"friction_gain": -0.1}, "friction_gain"),
    ({"friction_time_constant": 0.0}, "friction_time_constant"),
])
def test_bad_switching_parameters(override, field):
    with pytest.raises(ValueError, match=field):
        validate_controller(paper_controller("proposed", switching=SwitchingParams(**override)))
    with pytest.raises(ValueError, match="unknown switch variant"):
        swm.variant("bang-bang")


@pytest.fixture(scope="module")
def variant_runs():
    """Every setting on the paper's acceleration scenario (full model, float64, exact law)."""
    data, _ = paper_scenario("acceleration", P, duration=4.5)
    names = list(SETTINGS)
    ctrls = [paper_controller("proposed", switching=SETTINGS[n]) for n in names]
    traj = jax.jit(jax.vmap(lambda c: sim.simulate("full", data.initial_state, data.reference, P,
                                                   data.surface, c)))(stack(ctrls))
    return names, ctrls, data, traj


def _inputs(traj, i):
    m = jax.tree.map(lambda x: np.asarray(x[i]), traj.measurement)
    return np.column_stack([
        np.asarray(traj.v_ref[i]), np.asarray(traj.yaw_rate_ref[i]), m.encoder[:, 0], m.encoder[:, 1],
        m.pitch, m.pitch_rate, m.yaw_rate, m.imu_acc[:, 0], m.imu_acc[:, 1], m.motor_torque[:, 0],
        m.motor_torque[:, 1]])


def test_every_variant_frozen_python_and_c_match_jax(variant_runs, tmp_path):
    names, ctrls, data, traj = variant_runs
    harness = r"""
#include <stdio.h>
#include "twip_controller.h"
int main(void) {
    twip_state s; twip_inputs in; twip_outputs o;
    twip_reset(&s, 0.0, 0.0);
    while (scanf("%lf %lf %lf %lf %lf %lf %lf %lf %lf %lf %lf", &in.v_ref, &in.yaw_rate_ref,
                 &in.wheel_angle[0], &in.wheel_angle[1], &in.pitch, &in.pitch_rate, &in.yaw_rate,
                 &in.imu_ax, &in.imu_az, &in.torque[0], &in.torque[1]) == 11) {
        twip_step(&s, &in, &o);
        printf("%.17g %.17g %.17g\n", o.torque[0], o.torque[1], o.limiter);
    }
    return 0;
}
"""
    python = {}
    for i, name in enumerate(names):
        inputs = _inputs(traj, i)
        frozen = FrozenController(config_from_params(ctrls[i]))
        frozen = FrozenController.from_dict(frozen.config.to_dict())  # through the JSON form
        got, gates = [], []
        for row in inputs:
            got.append(frozen.step(*row))
            gates.append(frozen.last_info["limiter"])
        # measured: torques 9.8e-15 N·m, gates 1.1e-15 (C vs Python below: bit-equal)
        np.testing.assert_allclose(got, np.asarray(traj.torque[i]), rtol=1e-12, atol=1e-13,
                                   err_msg=name)
        np.testing.assert_allclose(gates, np.asarray(traj.info.limiter[i]), rtol=0, atol=1e-14,
                                   err_msg=name)
        python[name] = frozen.config, inputs, np.asarray(got), np.asarray(gates)
    # after the Python checks: no compiler is a reported skip (with TWIPJAX_REQUIRE_CC=1, a failure)
    for name, (config, inputs, got, gates) in python.items():
        binary = c_harness.compile_harness(tmp_path / name, c_header(config), harness)
        text = "\n".join(" ".join(repr(float(v)) for v in row) for row in inputs)
        out = np.loadtxt(subprocess.run([str(binary)], input=text, capture_output=True,
                                        text=True, check=True).stdout.splitlines())
        np.testing.assert_allclose(out[:, :2], got, rtol=1e-12, atol=1e-13, err_msg=name)
        np.testing.assert_allclose(out[:, 2], gates, atol=1e-12, err_msg=name)


def test_variant_signals(variant_runs):
    names, ctrls, _, traj = variant_runs
    info = {n: jax.tree.map(lambda x, i=i: np.asarray(x[i]), traj.info) for i, n in enumerate(names)}
    # plain: the indicator is max η and the threshold the paper's constant
    np.testing.assert_array_equal(info["plain"].indicator, info["plain"].eta.max(axis=1))
    assert np.all(info["plain"].threshold == 0.1)
    # the blend takes intermediate values; the on-off switches do not
    b = info["blend"].limiter
    assert np.any((b > 0.05) & (b < 0.95))
    for n in ("plain", "hysteresis", "filtered", "adaptive"):
        assert set(np.unique(info[n].limiter)) <= {0.0, 1.0}
    # the adaptive threshold is the documented formula of the logged signals
    sw = SETTINGS["adaptive"]
    m_t = P.m_body + 2 * P.m_wheel
    demand = np.abs(info["adaptive"].u_vel_command) / ((m_t * P.r**2 + 2 * P.J_wheel)
                                                       * P.wheel_acc_max)
    np.testing.assert_allclose(info["adaptive"].threshold,
                               0.1 + sw.friction_gain * info["adaptive"].friction_estimate
                               + sw.demand_gain * demand, rtol=1e-12)
    assert float(info["adaptive"].threshold.max()) > 0.15  # it does move


def test_filtered_indicator_delays_detection():
    """The paper's warning: a low-pass on the indicator delays the detection of a slip."""
    data, _ = paper_scenario("acceleration", P, duration=4.0)
    reference = reference_at(data.reference)
    ctrls = stack([paper_controller("proposed"),
                   paper_controller("proposed", switching=SETTINGS["filtered"])])
    m = jax.jit(jax.vmap(lambda c: swm.simulate_switching_metrics(
        "full", data.initial_state, reference, 4000, P, data.surface, c)))(ctrls)
    assert bool(jnp.all(m.slipped)) and bool(jnp.all(m.detected))
    assert float(m.detection_delay_s[0]) == pytest.approx(1e-3)  # plain: the next period
    assert float(m.detection_delay_s[1]) > float(m.detection_delay_s[0])
    assert float(m.switchings_per_s[0]) > 5.0  # the paper's chattering, on-off within ms


def test_hysteresis_reduces_switchings_on_the_paper_acceleration_scenario():
    """Monte-Carlo over the paper's acceleration profile (random ice, realistic sensors)."""
    ctrls = stack([paper_controller("proposed"),
                   paper_controller("proposed", switching=SETTINGS["hysteresis"])])
    run = jax.jit(lambda idx: mc.run_chunk(idx, 3, mc.Distributions(), P, ctrls,
                                           scenario="acceleration", duration=6.0,
                                           evaluate=swm.simulate_switching_metrics))
    _, m = run(jnp.arange(48))
    plain, hyst = (np.asarray(m.switchings_per_s[:, i]) for i in range(2))
    assert plain.mean() > 10.0
    assert hyst.mean() < 0.75 * plain.mean(), (plain.mean(), hyst.mean())


def test_friction_estimate_reads_mu_k_while_sliding():
    """PID on uniform ice spins its wheels; the ground then carries μ_k N, so μ̂ -> μ_k."""
    ice = make_surface([Patch(-10.0, 100.0, *ICE)])
    n = 700
    c = paper_controller("pid", switching=SwitchingParams(friction_time_constant=0.01))
    traj = jax.jit(lambda: sim.simulate("longitudinal", lon.rolling_state(P, v=0.5),
                                        Reference(jnp.full(n, 2.0), jnp.zeros(n)), P, ice, c))()
    slip = np.abs(np.asarray(traj.slip)).max(axis=1)
    mu = np.asarray(traj.info.friction_estimate)
    fallen = np.asarray(traj.fallen)
    sliding = (slip > 0.05) & ~fallen
    steady = sliding & np.concatenate([np.zeros(60, bool), sliding[:-60]])  # 60 ms into a slide
    assert steady.sum() > 50
    # F̂_d / N̂ with N̂ from the pitch signals: the ground carries μ_k N, so μ̂ reads μ_k.
    # 10 %: F̂_d (eq. 10) pairs the last period's measured torque with this period's ω̇, which lags
    # the ground force by a period where the torque changes fast (measured: 0.092 to 0.102)
    np.testing.assert_allclose(mu[steady], ICE[1], rtol=0.1)
    assert abs(mu[steady].mean() - ICE[1]) < 0.02 * ICE[1]


def test_metrics_of_the_limiter_extremes():
    """pid never engages; mtte engages once, at the first period, and stays."""
    data, _ = paper_scenario("acceleration", P, duration=2.0)
    reference = reference_at(data.reference)
    ctrls = stack([paper_controller("pid"), paper_controller("mtte")])
    m = jax.jit(jax.vmap(lambda c: swm.simulate_switching_metrics(
        "full", data.initial_state, reference, 2000, P, data.surface, c)))(ctrls)
    assert float(m.switchings_per_s[0]) == 0.0 and float(m.limiting_episode_s[0]) == 0.0
    assert float(m.pitch_oscillation_rms[0]) == 0.0
    assert float(m.switchings_per_s[1]) == pytest.approx(0.5)  # one switch in 2 s
    assert float(m.limiting_episode_s[1]) == pytest.approx(2.0)
    assert 0 < float(m.pitch_oscillation_rms[1]) < math.radians(5)


@pytest.mark.slow
def test_chattering_study_quick_run_and_resume(tmp_path, capsys):
    import json
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, str(root / "experiments" / "chattering.py"), "--quick", "--variants",
           "hysteresis", "--samples", "4", "--out", str(tmp_path)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["schema"] == "twipjax.switch_study" and doc["config"]["variants"] == ["hysteresis"]
    rows = doc["monte_carlo"]["acceleration"]
    assert set(rows) == {"hysteresis (untuned)", "hysteresis (tuned)"}
    assert set(doc["monte_carlo"]) == {"acceleration", "random", "acceleration, ideal sensors"}
    assert all(0 <= r["survival_rate"] <= 1 for r in rows.values())
    frozen = FrozenController.load(tmp_path / "variants" / "hysteresis_frozen_controller.json")
    assert 0 < frozen.config.switching["release_ratio"] < 1  # tuned, and still a hysteresis
    for name in ("traces.png", "metrics.png", "table.md"):
        assert (tmp_path / name).stat().st_size > 0
    # The resume, in-process (a second run of the script would only re-evaluate): the same
    # arguments find the tuned variant and rebuild it from its frozen file.
    sys.path.insert(0, str(root / "experiments"))
    import _switch_study as st

    args = st.parse(cmd[2:], "", ("hysteresis",))
    tuned = st.run_variants(tmp_path, args.names, P, args, "chattering.py")
    assert "hysteresis: already tuned (resume)" in capsys.readouterr().out
    assert st.describe(tuned["hysteresis"]) == doc["tuned"]["hysteresis"]
