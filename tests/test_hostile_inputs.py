"""Hostile inputs: property-based fuzzing of every loader and of the robot-side controller.

Loaders (the frozen controller of every schema version, gain schedules (v4) included, the robot
document, the Monte-Carlo distributions and ``--set``): a generated document either loads, with
every number inside its documented plausible range, or raises ``ValueError`` naming the field;
nothing else escapes.

Runtime: generated measurement sequences (NaN, ±inf, ±1e308, denormals, −0.0, encoder wraps and
jumps, the pitch at the fall angle) go through the Python ``FrozenController`` and the compiled
C header side by side, constant and gain-scheduled (v4) configurations alike. Both return finite
torques within the limit, agree to 1e-12 (the issue asks 1e-9; measured: bit for bit) and fault
at the same period with the same code.

The number of generated cases is set by the hypothesis profile (``tests/conftest.py``): ``ci``
(the default, derandomised, over 10 000 cases in this file) or ``nightly``
(``TWIPJAX_PROFILE=nightly``, 20× more, a fresh random seed each run).
"""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from c_harness import compile_harness, sanitizer_env
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from twipjax.control.c_export import c_header
from twipjax.control.frozen import (
    FAULT_CODES,
    FIELD_RANGES,
    FrozenConfig,
    FrozenController,
    paper_config,
)
from twipjax.dynamics.params import PLAUSIBLE_RANGES, RobotParams, robot_from_dict, robot_to_dict

ROOT = Path(__file__).resolve().parents[1]
G = 9.81

# -- generated values ----------------------------------------------------------------------------
HOSTILE_FLOATS = [math.nan, -math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -5e-324, 0.0,
                  -0.0, 1e-300, 2.2250738585072014e-308, 1.7976931348623157e308]
hostile_numbers = st.one_of(
    st.sampled_from(HOSTILE_FLOATS),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**400), max_value=10**400),
    st.sampled_from([10**309, -(10**309), 2**63, 2**64]),
)
hostile_values = st.one_of(
    hostile_numbers,
    st.none(), st.booleans(), st.text(max_size=12),
    st.lists(st.floats(allow_nan=False), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)
# Values of the right type inside and around the plausible ranges: most documents must get
# past the first field so that the later ones are reached.
near_range = st.one_of(st.floats(-2.0, 2.0), st.floats(-1e4, 1e4), st.floats(1e-9, 1e-3),
                       st.floats(0.0, 100.0))


def _paths(doc, prefix=()):
    for k, v in doc.items():
        yield prefix + (k,)
        if isinstance(v, dict):
            yield from _paths(v, prefix + (k,))


def _leaf_paths(doc, prefix=()):
    """Every field, list entry (an int in the path) included."""
    items = doc.items() if isinstance(doc, dict) else enumerate(doc)
    for k, v in items:
        yield prefix + (k,)
        if isinstance(v, (dict, list)):
            yield from _leaf_paths(v, prefix + (k,))


def _get_parent(doc, path):
    for k in path[:-1]:
        doc = doc[k]
    return doc


def _name(path):
    """The loader's name for a field: ``gain_schedule.K_P_v[1][2]``."""
    return "".join(f"[{k}]" if isinstance(k, int) else ("." if i else "") + k
                   for i, k in enumerate(path))


SCHEDULE = {"speed_knots": (-1.5, 0.0, 0.4, 1.5), "friction_knots": (0.0, 0.05, 0.3)}


def scheduled_config(mode="proposed") -> FrozenConfig:
    """A 4 x 3 gain schedule (every knot different) around the paper's gains, as a v4 file."""
    doc = paper_config(mode).to_dict()
    g = doc["gains"]
    s, m = len(SCHEDULE["speed_knots"]), len(SCHEDULE["friction_knots"])
    doc["gain_schedule"] = {
        "speed_knots_m_s": list(SCHEDULE["speed_knots"]),
        "friction_knots": list(SCHEDULE["friction_knots"]),
        **{k: [[g[k] * (0.8 + 0.4 * ((3 * i + 5 * j + q) % 7) / 6) for j in range(m)]
               for i in range(s)] for q, k in enumerate(("K_P_theta", "K_D_theta", "K_P_v", "K_I_v"))},
        "eta_threshold": [[0.06 + 0.02 * ((i + 2 * j) % 4) for j in range(m)] for i in range(s)],
    }
    for k in ("K_P_theta", "K_D_theta", "K_P_v", "K_I_v"):
        del g[k]
    del doc["eta_threshold"]
    return FrozenConfig.from_dict(doc)


def _documents():
    """Valid frozen documents of versions 1 to 4 (paper modes, a gain schedule, shipped files)."""
    docs = [paper_config(m).to_dict() for m in ("pid", "mtte", "proposed")]
    docs += [scheduled_config().to_dict()]
    docs += [json.loads(p.read_text()) for p in sorted((ROOT / "experiments").glob("frozen_*/*.json"))]
    v3 = copy.deepcopy(docs[2])
    v3["version"] = 3
    v3.pop("gain_schedule")
    v2 = copy.deepcopy(v3)
    v2["version"] = 2
    for k in ("wheel_rate_source", "encoder_period_rad"):
        v2["signal_processing"].pop(k)
    v1 = copy.deepcopy(v2)
    v1["version"] = 1
    v1.pop("switching")
    v1["robot"].pop("g")
    return docs + [v3, v2, v1]


VALID_DOCS = _documents()
V4_DOC, SCHEDULED_DOC, V3_DOC, V2_DOC, V1_DOC = (VALID_DOCS[i] for i in (2, 3, -3, -2, -1))


@st.composite
def mutated_documents(draw):
    """A valid document with 1–4 hostile mutations: replaced, deleted or added fields."""
    doc = copy.deepcopy(draw(st.sampled_from(VALID_DOCS)))
    touched = []
    for _ in range(draw(st.integers(1, 4))):
        paths = list(_leaf_paths(doc))
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        try:
            parent = _get_parent(doc, path)
            parent[path[-1]]
        except (KeyError, IndexError, TypeError):  # an earlier mutation removed it
            continue
        action = draw(st.sampled_from(["hostile", "near", "near", "delete", "add"]))
        if action == "hostile":
            parent[path[-1]] = draw(hostile_values)
        elif action == "near":
            parent[path[-1]] = draw(near_range)
        elif action == "delete":
            del parent[path[-1]]
        elif isinstance(parent, list):
            parent.append(draw(st.one_of(hostile_values, near_range)))
        else:
            parent[draw(st.text(min_size=1, max_size=6))] = draw(hostile_values)
        touched.append(path)
    return doc, touched


def _within(value, rng):
    low, high, low_open, high_open = rng
    return (value > low if low_open else value >= low) and (value < high if high_open else value <= high)


def _check_config(config: FrozenConfig):
    d = config.to_dict()
    scheduled = d["gain_schedule"] is not None
    for name, rng in FIELD_RANGES.items():
        section, _, key = name.rpartition(".")
        holder = (d[section] if section else d) if section != "gain_schedule" or scheduled else {}
        if key not in holder:
            assert scheduled and (name == "eta_threshold" or name.startswith("gains.K_")) \
                or not scheduled and section == "gain_schedule", name
            continue
        value = holder[key]
        values = [x for row in value for x in (row if isinstance(row, list) else [row])] \
            if isinstance(value, list) else [value]
        for x in values:
            assert math.isfinite(x) and _within(x, rng), (name, x)
    if scheduled:
        for key in ("speed_knots_m_s", "friction_knots"):
            knots = d["gain_schedule"][key]
            assert 1 <= len(knots) <= 64 and all(b > a for a, b in zip(knots, knots[1:])), knots


NOMINAL = [0.3, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, -G, 0.0, 0.0]


@settings(suppress_health_check=[HealthCheck.too_slow], max_examples=settings().max_examples * 50)
@given(mutated_documents())
def test_frozen_loader_raises_only_value_errors_naming_the_field(case):
    doc, touched = case
    try:
        ctrl = FrozenController.from_dict(doc)
    except ValueError as e:
        message = str(e)
        assert message.startswith(("field ", "twipjax.frozen_controller")), message
        return
    # Loaded: every number is finite and plausible, the file round-trips, the C header renders,
    # and the runtime is well behaved on an ordinary sequence.
    _check_config(ctrl.config)
    assert FrozenConfig.from_dict(json.loads(json.dumps(ctrl.config.to_dict()))) == ctrl.config
    header = c_header(ctrl.config)
    assert header.count("*/") == header.count("/*")  # provenance cannot close the comment
    limit = ctrl.config.torque_limit
    for k in range(20):
        row = list(NOMINAL)
        row[2] = row[3] = 0.002 * k
        tl, tr = ctrl.step(*row)
        assert math.isfinite(tl) and math.isfinite(tr) and abs(tl) <= limit and abs(tr) <= limit


def test_frozen_loader_names_the_field_of_each_single_bad_value():
    """Deterministic complement of the fuzz: one hostile value at a time, at every numeric field
    of every version, must be refused naming that field (not an earlier or a later one)."""
    for doc in (V4_DOC, SCHEDULED_DOC, V3_DOC, V2_DOC, V1_DOC):
        for path in _leaf_paths(doc):
            parent = _get_parent(doc, path)
            if not isinstance(parent[path[-1]], (int, float)) or path[-1] == "version" \
                    or path[0] == "provenance":
                continue
            for bad in (math.nan, math.inf, 1e308, -1e308, 10**400, "1", None, [], True):
                d = copy.deepcopy(doc)
                _get_parent(d, path)[path[-1]] = bad
                pattern = "field '" + _name(path).replace(".", r"\.").replace("[", r"\[")
                with pytest.raises(ValueError, match=pattern):
                    FrozenController.from_dict(d)
            field = _name(tuple(k for k in path if not isinstance(k, int)))  # a table's range
            if field in FIELD_RANGES and FIELD_RANGES[field][0] > 0:
                d = copy.deepcopy(doc)  # a denormal where a positive size belongs
                _get_parent(d, path)[path[-1]] = 5e-324
                with pytest.raises(ValueError, match=r"must lie in"):
                    FrozenController.from_dict(d)


def test_mode_and_version_of_the_wrong_type_are_value_errors():
    doc = VALID_DOCS[2]
    for field, bad in (("mode", []), ("mode", {}), ("version", True), ("version", 3.0),
                       ("version", [3]), ("schema", ["x"]),
                       ("signal_processing", [1]), ("provenance", "x")):
        d = copy.deepcopy(doc)
        d[field] = bad
        with pytest.raises(ValueError, match=field):
            FrozenController.from_dict(d)
    d = copy.deepcopy(doc)
    d["signal_processing"]["wheel_rate_source"] = ["gyro"]
    with pytest.raises(ValueError, match="wheel_rate_source"):
        FrozenController.from_dict(d)
    d = copy.deepcopy(doc)  # an encoder that wraps faster than the wheel may turn in a period
    d["signal_processing"]["encoder_period_rad"] = 0.2
    with pytest.raises(ValueError, match="encoder_period_rad"):
        FrozenController.from_dict(d)


def test_provenance_cannot_inject_code_into_the_c_header():
    doc = copy.deepcopy(VALID_DOCS[2])
    doc["provenance"]["source"] = "x */ int evil(void); /* \n#define TWIP_MODE 0"
    header = c_header(FrozenController.from_dict(doc).config)
    assert "evil" in header and "*/ int evil" not in header and "\n#define TWIP_MODE 0" not in header


# -- robot documents ---------------------------------------------------------------------------
ROBOT_DOC = robot_to_dict(RobotParams())


@settings(max_examples=settings().max_examples * 15)
@given(st.dictionaries(st.sampled_from(RobotParams._fields + ("bogus",)),
                       st.one_of(hostile_values, near_range), max_size=4),
       st.sampled_from([None, "params", "schema", "version"]))
def test_robot_loader_raises_only_value_errors(changes, drop):
    doc = copy.deepcopy(ROBOT_DOC)
    doc["params"].update(changes)
    if drop == "params":
        doc.pop("params")
    elif drop is not None:
        doc[drop] = [drop]
    try:
        robot = robot_from_dict(doc)
    except ValueError as e:
        assert any(name in str(e) for name in (*changes, "params", "schema", "version")), str(e)
        return
    for name in RobotParams._fields:
        low, high = PLAUSIBLE_RANGES[name]
        assert low <= getattr(robot, name) <= high


# -- Monte-Carlo distributions and --set -----------------------------------------------------------
@settings(max_examples=settings().max_examples * 15)
@given(st.dictionaries(st.sampled_from(
    ("ice_mu_s", "ice_mu_k_ratio", "patch_length", "one_wheel_prob", "mass_rel", "v_start",
     "v_step", "pitch_noise", "encoder_cpr", "sensor_delay", "attitude_time_constant",
     "initial_pitch_deg", "bogus")),
    st.one_of(hostile_values, near_range, st.tuples(near_range, near_range),
              st.lists(hostile_numbers, min_size=2, max_size=2)), max_size=4))
def test_distribution_loader_raises_only_value_errors(overrides):
    from twipjax.optimize import monte_carlo as mc

    try:
        d = mc.distributions_from_dict(overrides)
    except ValueError as e:
        assert "distribution field" in str(e) and any(k in str(e) for k in overrides), str(e)
        return
    for name, (low, high) in mc.PLAUSIBLE_BOUNDS.items():
        value = getattr(d, name)
        for v in (value if isinstance(value, tuple) else (value,)):
            assert math.isfinite(v) and low <= v <= high, (name, v)
        if isinstance(value, tuple):
            assert value[0] <= value[1]


@settings(max_examples=settings().max_examples * 5, deadline=None)
@given(st.lists(st.one_of(
    st.text(max_size=30),
    st.builds(lambda f, v: f"{f}={v}", st.sampled_from(("ice_mu_s", "mass_rel", "sensor_delay",
                                                       "bogus", "")),
              st.one_of(st.text(max_size=12), st.sampled_from(
                  ["[0.1,0.2]", "NaN", "Infinity", "[1e400,1]", "[" * 5000, "1e308", "[0,3]",
                   "0.5", "[0.2,0.1]", "{}", "null", "true"])))), max_size=3))
def test_monte_carlo_set_arguments_raise_only_value_errors(items):
    sys.path.insert(0, str(ROOT / "experiments"))
    import monte_carlo as script

    args = script.parse_args(["--samples", "1", "--out", "unused", "--controllers", "proposed",
                              *[f"--set={item}" for item in items]])
    try:
        config, dist, _, _ = script.resolve(args)
    except ValueError:
        return
    assert config["distributions"] == dist._asdict()


# -- the robot-side runtime, Python and C side by side ------------------------------------------
PERSISTENT_HARNESS = r"""
#include <stdio.h>
#include "twip_controller.h"
int main(void) {
    twip_state s; twip_inputs in; twip_outputs o; double r0, r1; char op;
    twip_reset(&s, 0.0, 0.0);
    while (scanf(" %c", &op) == 1) {
        if (op == 'R') {
            if (scanf("%lf %lf", &r0, &r1) != 2) return 2;
            twip_reset(&s, r0, r1);
        } else if (op == 'S') {
            if (scanf("%lf %lf %lf %lf %lf %lf %lf %lf %lf %lf %lf", &in.v_ref, &in.yaw_rate_ref,
                      &in.wheel_angle[0], &in.wheel_angle[1], &in.pitch, &in.pitch_rate,
                      &in.yaw_rate, &in.imu_ax, &in.imu_az, &in.torque[0], &in.torque[1]) != 11)
                return 3;
            twip_step(&s, &in, &o);
            printf("%.17g %.17g %d\n", o.torque[0], o.torque[1], o.fault);
        } else {
            return 4;
        }
        fflush(stdout);
    }
    return 0;
}
"""


def _runtime_configs():
    base = paper_config("proposed").to_dict()
    configs = {m: paper_config(m) for m in ("pid", "mtte", "proposed")}
    pd = copy.deepcopy(base)
    pd["signal_processing"]["wheel_rate_source"] = "pitch_difference"
    pd["signal_processing"]["encoder_period_rad"] = 0.0
    configs["pitch_difference_no_wrap"] = FrozenConfig.from_dict(pd)
    filt = copy.deepcopy(base)
    filt["signal_processing"]["filter_time_constant_s"] = 0.004
    filt["switching"].update(release_ratio=0.5, indicator_time_constant_s=0.003, blend_width=0.05,
                             friction_gain=0.3, demand_gain=0.1)
    configs["filtered_adaptive"] = FrozenConfig.from_dict(filt)
    counter = copy.deepcopy(base)  # a 16-bit counter at 1000 counts/rev, a low speed limit
    counter["signal_processing"].update(encoder_period_rad=65.536 * 2 * math.pi,
                                        max_wheel_speed_rad_s=40.0)
    counter["mode"] = "mtte"
    configs["counter_mtte"] = FrozenConfig.from_dict(counter)
    configs["scheduled_proposed"] = scheduled_config()  # a 4 x 3 gain schedule (v4)
    return configs


class CRuntime:
    """One compiled header, kept running: a reset line, then one line per step. ``sanitize``:
    the test-only AddressSanitizer + UndefinedBehaviorSanitizer build, which aborts at its first
    report."""

    def __init__(self, config, directory: Path, sanitize: bool = False):
        binary = compile_harness(directory, c_header(config), PERSISTENT_HARNESS, sanitize=sanitize)
        self.proc = subprocess.Popen([str(binary)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, bufsize=1,
                                     env=sanitizer_env() if sanitize else None)

    def run(self, rates, rows):
        lines = [f"R {rates[0]!r} {rates[1]!r}"] + ["S " + " ".join(repr(float(v)) for v in row)
                                                     for row in rows]
        self.proc.stdin.write("\n".join(lines) + "\n")
        self.proc.stdin.flush()
        out = []
        for _ in rows:
            line = self.proc.stdout.readline()
            assert line, self.proc.stderr.read()[-4000:]  # the process died: its report
            a, b, code = line.split()
            out.append((float(a), float(b), int(code)))
        return out

    def close(self):
        """End the process: exit status 0 and nothing on stderr (no sanitizer report)."""
        self.proc.stdin.close()
        code = self.proc.wait(timeout=30)
        err = self.proc.stderr.read()
        assert code == 0 and not err, (code, err[-4000:])


@pytest.fixture(scope="module")
def runtimes(tmp_path_factory):
    """Per configuration: the compiled header (-O2) and its sanitized twin, both kept running.
    Closing them at the end asserts that the sanitized ones exited cleanly with no report."""
    root = tmp_path_factory.mktemp("c_runtime")
    made = {name: (cfg, CRuntime(cfg, root / name), CRuntime(cfg, root / f"{name}_asan", True))
            for name, cfg in _runtime_configs().items()}
    yield made
    for _, c, asan in made.values():
        c.close()
        asan.close()


SPECIAL = [math.nan, -math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -5e-324, -0.0,
           1.7976931348623157e308]


@st.composite
def measurement_sequences(draw):
    """Ordinary rolling measurements with hostile events injected at random periods."""
    n = draw(st.integers(2, 40))
    speed = draw(st.floats(-2.0, 2.0))
    noise = st.floats(-0.05, 0.05)
    rows, phi = [], [0.0, 0.0]
    for k in range(n):
        pitch = 0.02 * math.sin(0.3 * k) + draw(noise) * 0.1
        for i in range(2):
            phi[i] += speed / 0.127 * 1e-3 + draw(noise) * 1e-3
        rows.append([speed, draw(noise), phi[0], phi[1], pitch, draw(noise), draw(noise),
                     draw(noise) * 10, -G + draw(noise), draw(noise) * 20, draw(noise) * 20])
    for _ in range(draw(st.integers(0, 4))):
        k, ch = draw(st.integers(0, n - 1)), draw(st.integers(0, 10))
        event = draw(st.sampled_from(["special", "wrap", "jump", "fall", "huge_finite",
                                      "float"]))
        if event == "special":
            rows[k][ch] = draw(st.sampled_from(SPECIAL))
        elif event == "wrap":  # the encoder wraps: every later reading shifts by a period
            wheel = 2 + draw(st.integers(0, 1))
            shift = draw(st.sampled_from([2 * math.pi, -2 * math.pi, 65.536 * 2 * math.pi]))
            for j in range(k, n):
                rows[j][wheel] -= shift
        elif event == "jump":
            wheel = 2 + draw(st.integers(0, 1))
            rows[k][wheel] += draw(st.floats(-20.0, 20.0))
        elif event == "fall":
            fall = math.radians(50.0)
            rows[k][4] = draw(st.sampled_from([fall, -fall, math.nextafter(fall, 2.0),
                                               math.nextafter(-fall, -2.0), 0.999 * fall]))
        elif event == "huge_finite":
            rows[k][ch] = draw(st.sampled_from([1e308, -1e308, 1e200, -1e154, 1e154]))
        else:
            rows[k][ch] = draw(st.floats(allow_nan=False, allow_infinity=False))
    rates = (draw(st.floats(-30.0, 30.0)), draw(st.floats(-30.0, 30.0)))  # within every limit
    return rates, rows


@settings(suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
          max_examples=settings().max_examples * 15, deadline=None)
@given(st.sampled_from(sorted(_runtime_configs())), measurement_sequences())
def test_python_and_c_runtimes_agree_on_hostile_sequences(runtimes, name, case):
    config, c_runtime, sanitized = runtimes[name]
    rates, rows = case
    ctrl = FrozenController(config)
    ctrl.reset(*rates)
    c_out = c_runtime.run(rates, rows)
    assert sanitized.run(rates, rows) == c_out  # the sanitized build: no report, same bits
    limit = config.torque_limit
    for k, (row, (cl, cr, c_code)) in enumerate(zip(rows, c_out)):
        tl, tr = ctrl.step(*row)
        code = 0 if ctrl.fault is None else FAULT_CODES[ctrl.fault]
        assert code == c_code, (k, ctrl.fault, c_code, row)
        for py, c in ((tl, cl), (tr, cr)):
            assert math.isfinite(py) and math.isfinite(c)
            assert abs(py) <= limit and abs(c) <= limit
            assert abs(py - c) <= 1e-12, (k, py, c)  # measured: bit for bit
        if code:
            assert (tl, tr) == (0.0, 0.0)


@settings(max_examples=settings().max_examples * 10)
@given(st.lists(st.one_of(hostile_values, st.floats()), min_size=11, max_size=11),
       st.integers(0, 5))
def test_python_step_never_raises_on_any_object(inputs, warmup):
    ctrl = FrozenController.paper()
    for _ in range(warmup):
        ctrl.step(*NOMINAL)
    tl, tr = ctrl.step(*inputs)
    assert math.isfinite(tl) and math.isfinite(tr) and abs(tl) <= 15.0 and abs(tr) <= 15.0
    if ctrl.fault is not None:
        assert (tl, tr) == (0.0, 0.0) and ctrl.fault in FAULT_CODES
        assert ctrl.step(*NOMINAL) == (0.0, 0.0)  # latched


def test_huge_finite_inputs_latch_the_intermediate_fault():
    """The defects the issue lists: 1e308 inputs used to raise OverflowError. Now an input whose
    products overflow latches fault 4; one whose products stay finite gives a finite, saturated
    command (a speed error of 1e200 m/s drives both wheels at the limit)."""
    expected = {0: "non-finite intermediate",  # v_ref: K_P_v · e_v overflows
                1: "non-finite intermediate",  # yaw-rate reference: K_P_yaw · e_yaw
                4: "pitch beyond the fall angle",
                5: "encoder jump",  # pitch rate enters ω = Δφ/dt + θ̇
                6: "non-finite intermediate",
                9: "non-finite intermediate",  # measured torques: their sum overflows in eq. (10)
                10: "non-finite intermediate"}
    for ch in range(11):
        ctrl = FrozenController.paper()
        ctrl.step(*NOMINAL)
        row = list(NOMINAL)
        row[ch] = 1e308
        tl, tr = ctrl.step(*row)
        assert ctrl.fault == expected.get(ch), (ch, ctrl.fault)
        assert math.isfinite(tl) and abs(tl) <= 15.0 and math.isfinite(tr) and abs(tr) <= 15.0
        if ctrl.fault:
            assert (tl, tr) == (0.0, 0.0)
    ctrl = FrozenController.paper()
    ctrl.step(*NOMINAL)
    row = list(NOMINAL)
    row[0] = 1e200
    assert ctrl.step(*row) == (-15.0, -15.0) and ctrl.fault is None
    ctrl = FrozenController.paper()
    ctrl.step(*NOMINAL)
    row[0], row[5] = NOMINAL[0], 1e200  # θ̇² overflows (was OverflowError from x**2): ω first
    assert ctrl.step(*row) == (0.0, 0.0) and ctrl.fault == "encoder jump"
    with pytest.raises(ValueError, match="wheel_rate_left"):
        ctrl.reset(math.nan, 0.0)


def test_hand_built_configs_are_validated_like_files():
    bad = paper_config("proposed")
    from dataclasses import replace

    for kwargs in ({"alpha": 5e-324}, {"robot": {**bad.robot, "l": 1e308}},
                   {"robot": {**bad.robot, "wheel_acc_max": 5e-324}}, {"gains": (1.0,)}):
        with pytest.raises(ValueError):
            FrozenController(replace(bad, **kwargs))
    with pytest.raises(ValueError):
        c_header(replace(bad, alpha=5e-324))
    sched = scheduled_config()
    for table in ({**sched.schedule, "speed_knots_m_s": (1.0, 0.5, 0.4, 1.5)},
                  {**sched.schedule, "K_P_v": sched.schedule["K_P_v"][:2]}, "table", None):
        with pytest.raises(ValueError, match="gain_schedule|gains|eta_threshold|malformed"):
            FrozenController(replace(sched, schedule=table))
