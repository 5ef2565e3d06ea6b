"""The residual MLP frozen (schema v4 ``residual`` section): the JSON file, the pure-Python runtime
and the C header against the JAX residual law (:mod:`twipjax.control.residual`).

Closed loops: the full plant with realistic sensors, 1.5 s onto a low-friction patch with a
velocity step (the proposed limiter toggles), an MLP with a nonzero output layer (|Δτ| up to
0.66 N·m), over the pid, mtte and proposed paper parts; none falls. The recorded measurements are
replayed through the runtimes.
"""

import hashlib
import json
import math
from dataclasses import replace

import c_harness
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control.c_export import c_header
from twipjax.control.controller import paper_controller, paper_law, params_from_frozen
from twipjax.control.frozen import (
    FAULT_CODES,
    FrozenConfig,
    FrozenController,
    config_from_controller,
    config_from_params,
    controller_from_config,
    residual_torque,
)
from twipjax.control.interface import Controller, Reference, stack_params
from twipjax.control.lqr import LQR_TRACTION
from twipjax.control.residual import (
    FEATURES,
    mlp_output,
    residual_controller,
    residual_from_frozen,
    residual_params,
)
from twipjax.dynamics import full
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import realistic_sensors
from twipjax.dynamics.surface import Patch, make_surface

P = paper_robot()
MODES = ("pid", "mtte", "proposed")
HIDDEN = 32
PY_JAX_ATOL = 1e-12  # N·m, Python runtime vs JAX (float64); measured 9.8e-15
C_PY_ATOL = 1e-9  # N·m, C (double) vs Python; measured 0 (the same operations, bit for bit)
FLOAT_ATOL = 2e-4  # N·m, the float build vs the double one (measured 1.9e-5)
PERIODS = 1500


def trained(mode, seed=11):
    """A trained-looking residual over the paper's ``mode``: Glorot W₁, random b₁, W₂ ~ N(0,
    0.3²/H), b₂ = 0.05 N·m and a nonzero feature centre."""
    rng = np.random.default_rng(seed)
    p = residual_params(paper_controller(mode), hidden=HIDDEN, seed=3)
    mlp = p.mlp._replace(b1=rng.normal(0.0, 0.3, HIDDEN),
                         w2=rng.normal(0.0, 0.3 / np.sqrt(HIDDEN), HIDDEN), b2=np.asarray(0.05))
    return residual_controller(p._replace(mlp=mlp, feature_centre=rng.normal(0.0, 0.01,
                                                                             len(FEATURES))))


def inputs_of(traj):
    """(n, 11) runtime inputs in ``FrozenController.step``'s order."""
    m = jax.tree.map(np.asarray, traj.measurement)
    return np.column_stack([np.asarray(traj.v_ref), np.asarray(traj.yaw_rate_ref),
                            m.encoder[:, 0], m.encoder[:, 1], m.pitch, m.pitch_rate, m.yaw_rate,
                            m.imu_acc[:, 0], m.imu_acc[:, 1], m.motor_torque[:, 0],
                            m.motor_torque[:, 1]])


def run_python(config, inputs, rates):
    """(torques (n, 2), Δτ (n,), faults) of the Python runtime on recorded inputs."""
    ctrl = FrozenController(config)
    ctrl.reset(*rates)
    torques, residuals, faults = [], [], []
    for row in inputs:
        torques.append(ctrl.step(*row))
        residuals.append(ctrl.last_info["residual"])
        faults.append(ctrl.fault)
    return np.array(torques), np.array(residuals), faults


@pytest.fixture(scope="module")
def closed_loops(tmp_path_factory):
    """Residual laws over pid, mtte and proposed, and the proposed one through JSON text and
    back (same sensor key as the original): (configs, JAX trajectories, initial wheel rates)."""
    laws = [trained(m) for m in MODES]
    path = FrozenController(config_from_controller(laws[2], {"source": "test"})).save(
        tmp_path_factory.mktemp("json") / "residual.json")
    back = controller_from_config(FrozenController.load(path).config)
    laws.append(back)
    batch = stack_params(laws[0], [law.params for law in laws])
    n = PERIODS
    ref = Reference(jnp.where(jnp.arange(n) < 300, 0.5, 1.5), jnp.zeros(n))
    surface = make_surface([Patch(0.3, 100.0, 0.15, 0.1)])
    init = full.rolling_state(P, v=0.5)
    keys = jnp.stack([jax.random.PRNGKey(k) for k in (1, 2, 3, 3)])
    traj = jax.jit(jax.vmap(lambda c, k: sim.simulate("full", init, ref, P, surface, c,
                                                      realistic_sensors(), k)))(batch, keys)
    traj = jax.tree.map(np.asarray, traj)
    configs = [config_from_controller(law) for law in laws]
    rate = 0.5 / P.r
    return configs, traj, (rate, rate)


def one(traj, i):
    return jax.tree.map(lambda x: x[i], traj)


def test_json_round_trip(closed_loops, tmp_path):
    configs, traj, _ = closed_loops
    law = trained("proposed")
    config = config_from_controller(law, {"source": "round trip", "seed": 11})
    path = FrozenController(config).save(tmp_path / "residual.json")
    doc = json.loads(path.read_text())
    assert doc["version"] == 4 and doc["residual"]["features"] == list(FEATURES)
    assert len(doc["residual"]["w1"]) == HIDDEN and len(doc["residual"]["w1"][0]) == len(FEATURES)
    again = FrozenController.load(path).config
    assert again == config
    back = residual_from_frozen(again).params
    p = law.params
    for name in ("w1", "b1", "w2", "b2"):
        np.testing.assert_array_equal(getattr(back.mlp, name), getattr(p.mlp, name), err_msg=name)
    for name in ("feature_centre", "feature_scale", "output_scale"):
        np.testing.assert_array_equal(getattr(back, name), getattr(p, name), err_msg=name)
    assert config_from_params(back.base, {"source": "round trip", "seed": 11}) \
        == replace(config, residual=None)
    # JSON -> JAX: the round-tripped law (run 3) gives run 2's torques, bit for bit
    assert configs[3] == configs[2]
    np.testing.assert_array_equal(traj.command[3], traj.command[2])
    assert np.abs(traj.info.residual[2]).max() > 0.1


def test_python_runtime_matches_the_jax_residual_law(closed_loops):
    configs, traj, rates = closed_loops
    assert not traj.fallen.any()
    assert traj.info.paper.limiter[1].min() == 1.0  # mtte: always limited
    gate = traj.info.paper.limiter[2]
    assert gate.max() == 1.0 and gate.min() == 0.0  # proposed: the switch toggles
    worst = worst_res = 0.0
    for i in range(3):
        run = one(traj, i)
        residual = run.info.residual
        assert np.abs(residual).max() > 0.3 and np.sqrt(np.mean(residual ** 2)) > 0.1  # active
        got, res, faults = run_python(configs[i], inputs_of(run), rates)
        assert faults == [None] * PERIODS
        worst = max(worst, float(np.abs(got - run.command).max()))
        worst_res = max(worst_res, float(np.abs(res - residual).max()))
        np.testing.assert_allclose(got, run.command, rtol=0, atol=PY_JAX_ATOL, err_msg=MODES[i])
        np.testing.assert_allclose(res, residual, rtol=0, atol=PY_JAX_ATOL, err_msg=MODES[i])
    print(f"Python vs JAX: max |Δ torque| {worst:.2e} N·m, max |Δ residual| {worst_res:.2e} N·m")


def test_c_header_matches_the_python_runtime_and_the_float_build_compiles(closed_loops, tmp_path):
    configs, traj, rates = closed_loops
    worst = worst_float = 0.0
    for i in range(3):
        inputs = inputs_of(one(traj, i))
        py, _, _ = run_python(configs[i], inputs, rates)
        c, faults = c_harness.run_c(configs[i], inputs, rates, tmp_path / MODES[i])
        assert not faults.any()
        worst = max(worst, float(np.abs(c - py).max()))
        np.testing.assert_allclose(c, py, rtol=0, atol=C_PY_ATOL, err_msg=MODES[i])
        if MODES[i] == "proposed":  # -Werror -Wconversion -Wdouble-promotion: clean
            f, f_faults = c_harness.run_c(configs[i], inputs, rates, tmp_path / "float",
                                          real="float")
            assert not f_faults.any()
            worst_float = float(np.abs(f - c).max())
            assert 0.0 < worst_float <= FLOAT_ATOL
    header = c_header(configs[2])
    assert "#define TWIP_TANH tanhf" in header and "#define TWIP_TANH tanh\n" in header
    assert "malloc" not in header and f"#define TWIP_N_HIDDEN {HIDDEN}" in header
    assert "residual MLP (32 hidden units)" in header
    print(f"C vs Python: max |Δ| {worst:.2e} N·m; float vs double: {worst_float:.2e} N·m")


def test_zero_output_layer_is_the_paper_law_in_python_and_c(closed_loops, tmp_path):
    """W₂ = 0, b₂ = 0 (any W₁, b₁, centre): the Python runtime and the C header give the paper
    law's torques exactly, on realistic-sensor inputs."""
    _, traj, rates = closed_loops
    inputs = inputs_of(one(traj, 2))
    p = trained("proposed").params
    zero = residual_controller(p._replace(mlp=p.mlp._replace(w2=np.zeros(HIDDEN),
                                                             b2=np.zeros(()))))
    config = config_from_controller(zero)
    paper = config_from_params(p.base)
    assert config.residual is not None and replace(config, residual=None) == paper
    py, res, _ = run_python(config, inputs, rates)
    want, _, _ = run_python(paper, inputs, rates)
    np.testing.assert_array_equal(py, want)
    np.testing.assert_array_equal(res, 0.0)
    c, _ = c_harness.run_c(config, inputs, rates, tmp_path / "zero")
    c_paper, _ = c_harness.run_c(paper, inputs, rates, tmp_path / "paper")
    np.testing.assert_array_equal(c, want)
    np.testing.assert_array_equal(c_paper, want)
    assert np.abs(np.diff(want, axis=0)).max() > 0.0  # not a trivial sequence


def test_residual_torque_is_the_jax_mlp():
    """The float port on one period's signals against ``mlp_output`` (no closed loop)."""
    config = config_from_controller(trained("proposed"))
    p = residual_from_frozen(config).params
    rng = np.random.default_rng(5)
    for _ in range(20):
        raw = rng.normal(0.0, 1.0, len(FEATURES)) * [0.05, 0.5, 0.5, 0.2, 0.5, 1.0, 8.0, 8.0]
        want = float(p.output_scale * mlp_output(p.mlp, jnp.asarray(
            (raw - p.feature_centre) * p.feature_scale)))
        got = residual_torque(config.residual, tuple(raw.tolist()))
        assert abs(got - want) <= 1e-14, (got, want)


def test_header_without_residual_is_unchanged():
    """The header of a file without a residual: the text of commit 80d3b87 (before the residual
    existed), byte for byte. A deliberate change to the C port updates the pinned digest."""
    config = config_from_params(paper_controller("proposed"), {
        "twipjax_version": "pinned", "source": "pin", "git_commit": None})
    header = c_header(config)
    assert "TWIP_TANH" not in header and "residual" not in header and "TWIP_N_HIDDEN" not in header
    assert hashlib.sha256(header.encode()).hexdigest() == HEADER_DIGEST


HEADER_DIGEST = "d93621c68581d9a6302f25edc42ccc5e22ffcdf671c6f2767bc605d22fc5ea1f"
"""sha256 of the proposed paper law's header (provenance pinned), as rendered at 80d3b87."""


# -- malformed residual sections -------------------------------------------------------------
def _small_doc(hidden=3):
    rng = np.random.default_rng(2)
    p = residual_params(paper_controller("proposed"), hidden=hidden)
    p = p._replace(mlp=p.mlp._replace(w2=rng.normal(0.0, 0.1, hidden)))
    return config_from_controller(residual_controller(p)).to_dict()


BIG = 4097


@pytest.mark.parametrize("mutate,field", [
    (lambda r: r["w1"][1].pop(), r"residual\.w1\[1\]'"),
    (lambda r: r["w1"][0].append(0.0), r"residual\.w1\[0\]'"),
    (lambda r: r.update(w1=3.0), r"residual\.w1'"),
    (lambda r: r.update(w1=[]), r"residual\.w1'"),
    (lambda r: r["b1"].append(0.0), r"residual\.b1'"),
    (lambda r: r["w2"].pop(), r"residual\.w2'"),
    (lambda r: r.update(b2=[0.0]), r"residual\.b2'"),
    (lambda r: r["feature_centre"].pop(), r"residual\.feature_centre'"),
    (lambda r: r.update(feature_scale=1.0), r"residual\.feature_scale'"),
    (lambda r: r["w1"][0].__setitem__(2, math.nan), r"residual\.w1\[0\]\[2\]'.*finite"),
    (lambda r: r["b1"].__setitem__(2, math.inf), r"residual\.b1\[2\]'.*finite"),
    (lambda r: r["w2"].__setitem__(0, 1e300), r"residual\.w2\[0\]'.*must lie in"),
    (lambda r: r["w1"][2].__setitem__(0, True), r"residual\.w1\[2\]\[0\]'"),
    (lambda r: r["feature_centre"].__setitem__(7, "0"), r"residual\.feature_centre\[7\]'"),
    (lambda r: r.update(b2=math.nan), r"residual\.b2'.*finite"),
    (lambda r: r.update(output_scale=0.0), r"residual\.output_scale'"),
    (lambda r: r.update(output_scale=-1.0), r"residual\.output_scale'"),
    (lambda r: r["features"].reverse(), r"residual\.features'.*in this order"),
    (lambda r: r["features"].pop(), r"residual\.features'"),
    (lambda r: r.update(features="pitch"), r"residual\.features'"),
    (lambda r: r.update(w1=[[0.0] * len(FEATURES)] * BIG, b1=[0.0] * BIG, w2=[0.0] * BIG),
     r"residual\.w1': 4097 hidden units, more than the 4096"),
    (lambda r: r.pop("w2"), r"residual\.w2': missing"),
    (lambda r: r.update(activation="relu"), r"residual\.activation': unknown"),
])
def test_malformed_residual_sections_are_refused_naming_the_field(tmp_path, mutate, field):
    doc = _small_doc()
    mutate(doc["residual"])
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))  # NaN and Infinity as literals, which must be refused
    with pytest.raises(ValueError, match="field '" + field):
        FrozenController.load(path)
    with pytest.raises(ValueError, match="field '" + field):
        FrozenConfig.from_dict(doc)


def test_residual_section_placement_and_hand_built_configs():
    doc = _small_doc()
    for bad in ([1.0], "mlp", 3):
        with pytest.raises(ValueError, match="field 'residual': expected an object or null"):
            FrozenController.from_dict({**doc, "residual": bad})
    assert FrozenController.from_dict({**doc, "residual": None}).config.residual is None
    old = {k: v for k, v in doc.items() if k != "gain_schedule"}
    with pytest.raises(ValueError, match="field 'residual': unknown"):
        FrozenController.from_dict({**old, "version": 3})  # v4 only
    config = FrozenConfig.from_dict(doc)
    for section in ({**config.residual, "w1": config.residual["w1"][:2]},
                    {k: v for k, v in config.residual.items() if k != "b1"}, "mlp"):
        with pytest.raises(ValueError, match="residual|malformed"):
            FrozenController(replace(config, residual=section))
        with pytest.raises(ValueError, match="residual|malformed"):
            c_header(replace(config, residual=section))


def test_only_the_paper_law_and_the_residual_have_a_frozen_runtime():
    with pytest.raises(ValueError, match="no frozen runtime.*contract for an arbitrary user"):
        config_from_controller(LQR_TRACTION)
    law = paper_law(paper_controller("mtte"))
    assert config_from_controller(law) == config_from_params(law.params)
    assert config_from_controller(law.params) == config_from_params(law.params)
    wrapped = Controller(init=law.init, step=lambda *a: law.step(*a), params=law.params)
    with pytest.raises(ValueError, match="no frozen runtime"):
        config_from_controller(wrapped)  # a wrapper is another law
    with pytest.raises(ValueError, match="expected a twipjax.control.interface.Controller"):
        config_from_controller("twipjax.control.residual:RESIDUAL")
    residual = config_from_controller(trained("pid"))
    with pytest.raises(ValueError, match="residual MLP.*controller_from_config"):
        params_from_frozen(residual)
    with pytest.raises(ValueError, match="no residual section"):
        residual_from_frozen(config_from_params(law.params))
    back = controller_from_config(config_from_params(law.params))
    assert back.name == "mtte" and config_from_controller(back) == config_from_params(law.params)


def test_a_huge_input_through_the_residual_faults_in_python_and_c(tmp_path):
    """Finite but huge inputs that overflow the MLP's features: fault 4 (non-finite
    intermediate) in both runtimes, zero torque, never a NaN."""
    config = config_from_controller(trained("proposed"))
    ctrl = FrozenController(config)
    nominal = [0.3, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, -P.g, 0.0, 0.0]
    huge = list(nominal)
    huge[0] = 1e308  # v_ref: e_v and the integral stay finite, the velocity command does not
    rows = np.array([nominal, nominal, huge, nominal])
    py = [ctrl.step(*row) for row in rows]
    assert py[2] == (0.0, 0.0) and ctrl.fault is not None
    c, faults = c_harness.run_c(config, rows, (0.0, 0.0), tmp_path / "huge")
    assert faults.tolist() == [0, 0, FAULT_CODES[ctrl.fault], FAULT_CODES[ctrl.fault]]
    np.testing.assert_array_equal(c, np.array(py))
