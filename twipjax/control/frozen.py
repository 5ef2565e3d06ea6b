"""The frozen, exact controller that runs on the robot: pure Python, no JAX.

``FrozenController`` is the JAX controller of :mod:`twipjax.control.controller` at temperature 0 —
the same law, the same signal processing, the same order of floating-point operations — written
in plain Python floats so that a 1 kHz loop on a small robot computer can run it. Importing this
module never imports JAX (a test checks it in a subprocess).

Units and signs (as the JAX controller): m, s, rad, N·m; pitch forward lean positive; wheel angles
and torques positive rolling/driving forward; yaw counter-clockwise seen from above positive; IMU
accelerations in the eq. (7) convention (upright at rest ``ax = 0``, ``az = −g``).

Every input's convention (relative encoders that may wrap, the eq.-(7) IMU, signs, units) is in
:meth:`FrozenController.step`'s docstring: read it before wiring a robot.

Safety: a NaN or inf input, a reconstructed wheel speed above ``max_wheel_speed`` (an encoder
jump; a wrap of the encoder is unwrapped first and never trips it), or a pitch beyond
``fall_angle_deg`` latches a fault; from then on ``step`` returns zero torque until ``reset()``.
Nothing in the law divides by the wheel speed.

File format (``frozen_controller.json``, schema ``twipjax.frozen_controller`` version 4)::

    {"schema": "twipjax.frozen_controller", "version": 4,
     "mode": "pid" | "mtte" | "proposed", "control_period_s": 0.001,
     "gains": {"K_P_theta", "K_D_theta", "K_P_v", "K_I_v"  (all < 0), "K_P_yaw", "K_I_yaw" (>= 0)},
     "eta_threshold": η* (> 0), "alpha": α (0 < α <= 1),
     "robot": {"r", "J_wheel", "m_body", "m_wheel", "l", "l_imu", "wheel_acc_max", "g"} (all > 0),
     "torque_limit_nm": per-wheel command limit (> 0),
     "signal_processing": {"filter_time_constant_s" (>= 0), "mtt_slew_rate_nm_per_s" (>= 0),
                           "max_wheel_speed_rad_s" (> 0), "fall_angle_deg" (0 < · < 90),
                           "wheel_rate_source": "gyro" | "pitch_difference",
                           "encoder_period_rad" (>= 0; 0: encoders never wrap)},
     "switching": {"release_ratio" (0 < · <= 1), "indicator_time_constant_s" (>= 0),
                   "blend_width" (>= 0), "friction_gain" (>= 0), "demand_gain" (>= 0),
                   "friction_time_constant_s" (> 0)},
     "gain_schedule": null | {
         "speed_knots_m_s": [V_0 < … < V_{S−1}]  (1 <= S <= 64, each in [−100, 100]),
         "friction_knots": [μ_0 < … < μ_{M−1}]   (1 <= M <= 64, each in [0, 10]),
         "K_P_theta", "K_D_theta", "K_P_v", "K_I_v", "eta_threshold":
             S lists of M numbers each (row s: speed knot s), in the constants' ranges},
     "residual": {                               (optional; absent or null: none)
         "features": RESIDUAL_FEATURES, exactly, in order,
         "feature_centre", "feature_scale": F numbers each (feature units, 1 / unit),
         "output_scale": σ_τ N·m (> 0), "w1": H lists of F numbers (1 <= H <= 4096),
         "b1", "w2": H numbers each, "b2": a number   (every number within ±1e6)},
     "provenance": {"twipjax_version", "git_commit", "source", "loss", "seed"}}

With a ``gain_schedule`` object the four longitudinal gains and η* live only in its tables: the
``gains`` section then holds just ``K_P_yaw`` and ``K_I_yaw``, and ``eta_threshold`` is absent.
Each period the runtime reads them at its own chassis-speed estimate V = r ω̄ (signed, m/s) and
friction in use μ̂ (this period's, as the switch uses it), bilinearly, clamped to the knot
range (:mod:`twipjax.control.schedule` states the formula; :func:`knot_cell` and
:func:`bilinear` are its float port). A constant file (``null``) runs the same code on a 1×1
table, which is the constant law exactly. Version 1–3 files have no ``gain_schedule``.

A ``residual`` section adds the learned residual of :mod:`twipjax.control.residual` to the
paper's total torque before the split and the clip, ``τ' = τ + σ_τ (W₂ tanh(W₁ f + b₁) + b₂)``
with ``f = (s − centre) ⊙ scale`` over this period's signals ``s`` = (θ, θ̇, V_ref − r ω̄,
∫(V_ref − r ω̄) dt, ζ, gate, τ̂_max, τ) (:func:`residual_torque` is its float port). Files
without one load, run and render exactly as before the section existed.

The contract for an arbitrary user controller. ``FrozenController`` and the C header
(:mod:`twipjax.control.c_export`) run two laws only, each at temperature 0: the paper's law
(:func:`twipjax.control.controller.paper_law`, any mode and variant) and the paper's law plus the
residual MLP (:func:`twipjax.control.residual.residual_controller`).
:func:`config_from_controller` freezes either (any other law is a ``ValueError``), and
:func:`controller_from_config` gives the JAX law back. Both runtimes read, every period, the
eleven inputs of :meth:`FrozenController.step` in that order and those units (SI; pitch forward
lean positive; encoders relative to the body, may wrap; IMU in the eq. (7) convention; the
measured torque of the previous command), which are the fields of
:class:`twipjax.dynamics.sensors.Measurement` plus the two set-points of
:class:`~twipjax.control.interface.Reference`. For a law of your own (a
:class:`~twipjax.control.interface.Controller`) write its runtime in your language: ``init``
once from the first measurement (and the known wheel rates) and ``step`` once a period, on the
same inputs in the same conventions, returning the (left, right) wheel torques in N·m. Test it
against the JAX law in closed loop with :func:`twipjax.sim.external_loop` (the JAX plant and
sensors, your runtime computing the torques; ``tests/c_closed_loop.py`` does this for the C
header), and on recorded JAX trajectories (``tests/test_frozen_residual.py``), with a stated
tolerance.

``switching`` is the proposed limiter's switch (plain, hysteresis, filtered indicator, blend,
friction-adaptive threshold; see :mod:`twipjax.control.controller`). Version 1 files (no
``switching``, no ``robot.g``) still load: they get the paper's plain switch and g = 9.81 m/s².
Version 1 and 2 files (no ``wheel_rate_source`` / ``encoder_period_rad``) load with the law they
were frozen with, ``"pitch_difference"``, and a 2π encoder period (which leaves every increment
below π, the only ones those versions accepted, unchanged); re-freeze them to get the gyro law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twipjax import __version__
from twipjax.control.defaults import (
    CONTROL_PERIOD,
    ENCODER_PERIOD,
    FALL_ANGLE_DEG,
    MAX_RESIDUAL_HIDDEN,
    MAX_SCHEDULE_KNOTS,
    MODES,
    MTT_SLEW_RATE,
    PAPER_ALPHA,
    PAPER_ETA_THRESHOLD,
    PAPER_GAINS,
    PAPER_YAW_GAINS,
    PLAIN_SWITCHING,
    RESIDUAL_FEATURES,
    SCHEDULE_FRICTION_RANGE,
    SCHEDULE_SPEED_RANGE,
    WHEEL_RATE_SOURCES,
)
from twipjax.dynamics.params import PLAUSIBLE_RANGES, RobotParams
from twipjax.jsonio import (
    atomic_write_json,
    check_document,
    finite_float,
    number_in,
    read_json,
)

SCHEMA = "twipjax.frozen_controller"
VERSION = 4
READABLE_VERSIONS = (1, 2, 3, 4)
GAIN_NAMES = ("K_P_theta", "K_D_theta", "K_P_v", "K_I_v")
YAW_GAIN_NAMES = ("K_P_yaw", "K_I_yaw")
ROBOT_FIELDS = ("r", "J_wheel", "m_body", "m_wheel", "l", "l_imu", "wheel_acc_max", "g")
SWITCHING_FIELDS = {  # JSON name -> SwitchingParams field
    "release_ratio": "release_ratio",
    "indicator_time_constant_s": "indicator_time_constant",
    "blend_width": "blend_width",
    "friction_gain": "friction_gain",
    "demand_gain": "demand_gain",
    "friction_time_constant_s": "friction_time_constant",
}
V1_GRAVITY = 9.81
PROCESSING_FIELDS = ("filter_time_constant_s", "mtt_slew_rate_nm_per_s", "max_wheel_speed_rad_s",
                     "fall_angle_deg", "wheel_rate_source", "encoder_period_rad")
V2_PROCESSING_FIELDS = PROCESSING_FIELDS[:4]
LEGACY_WHEEL_RATE_SOURCE = "pitch_difference"
"""The law version 1 and 2 files were frozen with (they load with it, unchanged)."""
SCHEDULE_KNOTS = ("speed_knots_m_s", "friction_knots")
SCHEDULE_TABLES = GAIN_NAMES + ("eta_threshold",)
"""A v4 ``gain_schedule``'s knot lists and its S × M tables (in the C header's table order)."""
RESIDUAL_FIELDS = ("features", "feature_centre", "feature_scale", "output_scale", "w1", "b1", "w2",
                   "b2")
"""A v4 ``residual`` section's fields (module docstring), in the file's order."""
PROVENANCE_FIELDS = ("twipjax_version", "git_commit", "source", "loss", "seed")
NON_FINITE_INTERMEDIATE = "non-finite intermediate"
"""Fault reason (C code 4): a finite but huge input overflowed an estimate or an integrator."""
FAULT_CODES = {"non-numeric input": 1, "non-finite input": 1, "non-finite wheel rate": 1,
               "pitch beyond the fall angle": 2, "encoder jump": 3, NON_FINITE_INTERMEDIATE: 4}
"""The C header's ``out.fault`` code of each reason ``FrozenController.fault`` can hold."""
DEFAULT_MAX_WHEEL_SPEED = 150.0
"""rad/s (19 m/s at r = 0.127 m): an encoder step beyond ``max_wheel_speed · dt`` is a fault."""


FIELD_RANGES = {
    # JSON field -> (low, high, low_open, high_open): the plausible range the loader accepts.
    "control_period_s": (1e-5, 1.0, False, False),
    "gains.K_P_theta": (-1e6, 0.0, False, True),
    "gains.K_D_theta": (-1e6, 0.0, False, True),
    "gains.K_P_v": (-1e6, 0.0, False, True),
    "gains.K_I_v": (-1e6, 0.0, False, True),
    "gains.K_P_yaw": (0.0, 1e6, False, False),
    "gains.K_I_yaw": (0.0, 1e6, False, False),
    "eta_threshold": (1e-6, 1e3, False, False),
    "alpha": (1e-3, 1.0, False, False),
    "torque_limit_nm": PLAUSIBLE_RANGES["torque_max"] + (False, False),
    "signal_processing.filter_time_constant_s": (0.0, 10.0, False, False),
    "signal_processing.mtt_slew_rate_nm_per_s": (0.0, 1e9, False, False),
    "signal_processing.max_wheel_speed_rad_s": (1e-2, 1e5, False, False),
    "signal_processing.fall_angle_deg": (0.0, 90.0, True, True),
    "signal_processing.encoder_period_rad": (0.0, 1e15, False, False),
    "switching.release_ratio": (0.0, 1.0, True, False),
    "switching.indicator_time_constant_s": (0.0, 10.0, False, False),
    "switching.blend_width": (0.0, 1e3, False, False),
    "switching.friction_gain": (0.0, 1e3, False, False),
    "switching.demand_gain": (0.0, 1e3, False, False),
    "switching.friction_time_constant_s": (1e-4, 100.0, False, False),
    **{f"robot.{k}": PLAUSIBLE_RANGES[k] + (False, False) for k in ROBOT_FIELDS},
    "gain_schedule.speed_knots_m_s": SCHEDULE_SPEED_RANGE + (False, False),
    "gain_schedule.friction_knots": SCHEDULE_FRICTION_RANGE + (False, False),
}
FIELD_RANGES.update({f"gain_schedule.{k}": FIELD_RANGES[f"gains.{k}"] for k in GAIN_NAMES})
FIELD_RANGES["gain_schedule.eta_threshold"] = FIELD_RANGES["eta_threshold"]
"""Every numeric field's plausible range (SI units; the gains' signs follow §2.2; a
``gain_schedule`` list or table applies its range to each entry). Outside it a value is a typing
error, and the extremes of the double range (denormals, 1e308) would make the
runtime's constants overflow or vanish: the loader refuses them with a ``ValueError``."""
RESIDUAL_RANGES = {f"residual.{k}": (-1e6, 1e6, False, False) for k in RESIDUAL_FIELDS[1:]}
RESIDUAL_RANGES["residual.output_scale"] = (0.0, 1e6, True, False)
"""The optional ``residual`` section's ranges, as :data:`FIELD_RANGES` (a list applies its range
to each entry): a weight beyond ±1e6 is a typing error and would overflow the float build."""
MAX_TEXT = 1000
"""Longest provenance string accepted (characters)."""


def _section(doc, name):
    value = doc.get(name)
    if not isinstance(value, dict):
        raise ValueError(f"field {name!r}: missing or not an object")
    return value


def _number(section, key, where):
    name = f"{where}.{key}" if where else key
    if key not in section:
        raise ValueError(f"field {name!r}: missing")
    low, high, low_open, high_open = FIELD_RANGES[name]
    return number_in(section[key], name, low, high, low_open=low_open, high_open=high_open)


def _choice(section, key, choices, where=""):
    name = f"{where}.{key}" if where else key
    value = section.get(key)
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"field {name!r}: expected one of {sorted(choices)}, got "
                         f"{str(value)[:40]!r}")
    return value


def _no_unknown(section, allowed, where):
    unknown = sorted(str(k) for k in set(section) - set(allowed))
    if unknown:
        raise ValueError(f"field '{where + '.' if where else ''}{unknown[0][:40]}': unknown field")


def _knots(section, key) -> tuple:
    name = f"gain_schedule.{key}"
    raw = section.get(key)
    if not isinstance(raw, list) or not 1 <= len(raw) <= MAX_SCHEDULE_KNOTS:
        raise ValueError(f"field {name!r}: expected a list of 1 to {MAX_SCHEDULE_KNOTS} numbers")
    low, high, low_open, high_open = FIELD_RANGES[name]
    knots = tuple(number_in(x, f"{name}[{i}]", low, high, low_open=low_open, high_open=high_open)
                  for i, x in enumerate(raw))
    for i in range(1, len(knots)):
        if not knots[i] > knots[i - 1]:
            raise ValueError(f"field {name!r}: knots must be strictly increasing, got "
                             f"{knots[i - 1]:g} then {knots[i]:g} at [{i}]")
    return knots


def _table(section, key, shape) -> tuple:
    name = f"gain_schedule.{key}"
    raw = section.get(key)
    if not isinstance(raw, list) or len(raw) != shape[0] \
            or not all(isinstance(row, list) and len(row) == shape[1] for row in raw):
        raise ValueError(f"field {name!r}: expected {shape[0]} lists (one per speed knot) of "
                         f"{shape[1]} numbers (one per friction knot)")
    low, high, low_open, high_open = FIELD_RANGES[name]
    return tuple(tuple(number_in(x, f"{name}[{i}][{j}]", low, high, low_open=low_open,
                                 high_open=high_open) for j, x in enumerate(row))
                 for i, row in enumerate(raw))


def _schedule(doc) -> dict:
    sched = doc["gain_schedule"]
    if not isinstance(sched, dict):
        raise ValueError("field 'gain_schedule': expected an object or null")
    _no_unknown(sched, SCHEDULE_KNOTS + SCHEDULE_TABLES, "gain_schedule")
    out = {k: _knots(sched, k) for k in SCHEDULE_KNOTS}
    shape = tuple(len(out[k]) for k in SCHEDULE_KNOTS)
    out.update({k: _table(sched, k, shape) for k in SCHEDULE_TABLES})
    return out


def _numbers(raw, name, n, what) -> tuple:
    """``n`` numbers of the ``residual`` section, each in the field's range."""
    if not isinstance(raw, list) or len(raw) != n:
        raise ValueError(f"field {name!r}: expected a list of {n} numbers ({what})")
    low, high, low_open, high_open = RESIDUAL_RANGES[name.split("[")[0]]
    return tuple(number_in(x, f"{name}[{i}]", low, high, low_open=low_open, high_open=high_open)
                 for i, x in enumerate(raw))


def _residual(raw) -> dict:
    """The validated v4 ``residual`` section (module docstring): shapes, then every number."""
    if not isinstance(raw, dict):
        raise ValueError("field 'residual': expected an object or null")
    _no_unknown(raw, RESIDUAL_FIELDS, "residual")
    for k in RESIDUAL_FIELDS:
        if k not in raw:
            raise ValueError(f"field 'residual.{k}': missing")
    if raw["features"] != list(RESIDUAL_FEATURES):
        raise ValueError(f"field 'residual.features': expected {list(RESIDUAL_FEATURES)} in this "
                         "order (twipjax.control.residual.FEATURES), got "
                         f"{str(raw['features'])[:200]}")
    f = len(RESIDUAL_FEATURES)
    w1 = raw["w1"]
    if not isinstance(w1, list) or not w1:
        raise ValueError(f"field 'residual.w1': expected H lists (one per hidden unit, 1 <= H <= "
                         f"{MAX_RESIDUAL_HIDDEN}) of {f} numbers (one per feature)")
    hidden = len(w1)
    if hidden > MAX_RESIDUAL_HIDDEN:
        raise ValueError(f"field 'residual.w1': {hidden} hidden units, more than the "
                         f"{MAX_RESIDUAL_HIDDEN} a frozen file may hold")
    per_feature, per_unit = f"one per feature of {f}", f"one per hidden unit, H = {hidden}"
    return {
        "features": RESIDUAL_FEATURES,
        "feature_centre": _numbers(raw["feature_centre"], "residual.feature_centre", f,
                                   per_feature),
        "feature_scale": _numbers(raw["feature_scale"], "residual.feature_scale", f, per_feature),
        "output_scale": number_in(raw["output_scale"], "residual.output_scale",
                                  *RESIDUAL_RANGES["residual.output_scale"][:2], low_open=True),
        "w1": tuple(_numbers(row, f"residual.w1[{j}]", f, per_feature) for j, row in enumerate(w1)),
        "b1": _numbers(raw["b1"], "residual.b1", hidden, per_unit),
        "w2": _numbers(raw["w2"], "residual.w2", hidden, per_unit),
        "b2": number_in(raw["b2"], "residual.b2", *RESIDUAL_RANGES["residual.b2"][:2]),
    }


def _provenance(prov) -> dict:
    if not isinstance(prov, dict):
        raise ValueError("field 'provenance': expected an object")
    _no_unknown(prov, PROVENANCE_FIELDS, "provenance")
    out = {}
    for k, v in prov.items():
        name = f"provenance.{k}"
        if v is None:
            out[k] = None
        elif k == "loss":
            out[k] = finite_float(v, name)
        elif k == "seed":
            if isinstance(v, bool) or not isinstance(v, int) or abs(v) >= 2**63:
                raise ValueError(f"field {name!r}: expected an integer below 2**63 or null")
            out[k] = v
        elif not isinstance(v, str) or len(v) > MAX_TEXT:
            raise ValueError(f"field {name!r}: expected a string of at most {MAX_TEXT} "
                             "characters or null")
        else:
            out[k] = v
    return out


@dataclass(frozen=True)
class FrozenConfig:
    """Validated contents of a frozen-controller document."""

    mode: str
    dt: float
    gains: tuple | None  # (K_Pθ, K_Dθ, K_Pv, K_Iv); None with a gain schedule
    yaw_gains: tuple  # (K_Pψ, K_Iψ)
    eta_threshold: float | None  # None with a gain schedule
    alpha: float
    robot: dict
    torque_limit: float
    filter_time_constant: float
    mtt_slew_rate: float
    max_wheel_speed: float
    fall_angle_deg: float
    provenance: dict = field(default_factory=dict)
    switching: dict = field(default_factory=lambda: dict(PLAIN_SWITCHING))
    wheel_rate_source: str = "gyro"
    encoder_period: float = ENCODER_PERIOD
    # None, or {"speed_knots_m_s": (S,), "friction_knots": (M,), "K_P_theta", …, "eta_threshold":
    # S tuples of M floats}: the v4 gain schedule (module docstring)
    schedule: dict | None = None
    # None, or {"features": RESIDUAL_FEATURES, "feature_centre": (F,), "feature_scale": (F,),
    # "output_scale": σ_τ, "w1": H tuples of F, "b1": (H,), "w2": (H,), "b2": float}: the v4
    # residual MLP (module docstring)
    residual: dict | None = None

    def to_dict(self) -> dict:
        """The configuration as a current-version (v4) document, the inverse of :meth:`from_dict`.

        Field names and units are the file format's (module docstring): seconds, N·m, rad/s,
        degrees. With a gain schedule the ``gains`` section holds only the yaw gains and
        ``eta_threshold`` is left out; an older version's configuration is written as v4. The
        ``residual`` section is written only when there is one.
        """
        scheduled = self.schedule is not None
        gains = dict(zip(YAW_GAIN_NAMES, self.yaw_gains)) if scheduled else \
            dict(zip(GAIN_NAMES + YAW_GAIN_NAMES, self.gains + self.yaw_gains))
        return {
            "schema": SCHEMA,
            "version": VERSION,
            "mode": self.mode,
            "control_period_s": self.dt,
            "gains": gains,
            **({} if scheduled else {"eta_threshold": self.eta_threshold}),
            "alpha": self.alpha,
            "robot": dict(self.robot),
            "torque_limit_nm": self.torque_limit,
            "signal_processing": {
                "filter_time_constant_s": self.filter_time_constant,
                "mtt_slew_rate_nm_per_s": self.mtt_slew_rate,
                "max_wheel_speed_rad_s": self.max_wheel_speed,
                "fall_angle_deg": self.fall_angle_deg,
                "wheel_rate_source": self.wheel_rate_source,
                "encoder_period_rad": self.encoder_period,
            },
            "switching": {k: self.switching[f] for k, f in SWITCHING_FIELDS.items()},
            "gain_schedule": None if not scheduled else {
                **{k: list(self.schedule[k]) for k in SCHEDULE_KNOTS},
                **{k: [list(row) for row in self.schedule[k]] for k in SCHEDULE_TABLES}},
            **({} if self.residual is None else {"residual": {
                k: (float(v) if k in ("output_scale", "b2") else
                    [list(row) for row in v] if k == "w1" else list(v))
                for k, v in ((k, self.residual[k]) for k in RESIDUAL_FIELDS)}}),
            "provenance": dict(self.provenance),
        }

    @staticmethod
    def from_dict(doc: Any) -> FrozenConfig:
        """Validate a document of any readable version; only ``ValueError`` escapes, naming the
        field. Every number must be finite and lie in :data:`FIELD_RANGES`."""
        if not isinstance(doc, dict):
            raise ValueError(f"{SCHEMA}: expected a JSON object, got {type(doc).__name__}")
        version = doc.get("version")
        if isinstance(version, bool) or not isinstance(version, int) \
                or version not in READABLE_VERSIONS:
            raise ValueError(f"field 'version': {SCHEMA} schema version {str(version)[:40]} is not "
                             f"supported (this twipjax reads versions {READABLE_VERSIONS})")
        check_document(doc, SCHEMA, version)
        v1 = version == 1
        if version >= 4 and "gain_schedule" not in doc:
            raise ValueError("field 'gain_schedule': missing (null for constant gains)")
        scheduled = version >= 4 and doc["gain_schedule"] is not None
        if scheduled and not isinstance(doc["gain_schedule"], dict):
            raise ValueError("field 'gain_schedule': expected an object or null")
        _no_unknown(doc, ("schema", "version", "mode", "control_period_s", "gains", "alpha",
                          "robot", "torque_limit_nm", "signal_processing", "provenance")
                    + (() if v1 else ("switching",)) + (() if scheduled else ("eta_threshold",))
                    + (("gain_schedule", "residual") if version >= 4 else ()), "")
        mode = _choice(doc, "mode", MODES)
        dt = _number(doc, "control_period_s", "")
        g = _section(doc, "gains")
        _no_unknown(g, YAW_GAIN_NAMES if scheduled else GAIN_NAMES + YAW_GAIN_NAMES, "gains")
        gains = None if scheduled else tuple(_number(g, k, "gains") for k in GAIN_NAMES)
        yaw = tuple(_number(g, k, "gains") for k in YAW_GAIN_NAMES)
        eta = None if scheduled else _number(doc, "eta_threshold", "")
        alpha = _number(doc, "alpha", "")
        rob = _section(doc, "robot")
        robot_fields = ROBOT_FIELDS[:-1] if v1 else ROBOT_FIELDS
        _no_unknown(rob, robot_fields, "robot")
        robot = {k: _number(rob, k, "robot") for k in robot_fields}
        robot.setdefault("g", V1_GRAVITY)
        limit = _number(doc, "torque_limit_nm", "")
        sp = _section(doc, "signal_processing")
        legacy = version < 3
        numeric = V2_PROCESSING_FIELDS + (() if legacy else ("encoder_period_rad",))
        _no_unknown(sp, V2_PROCESSING_FIELDS if legacy else PROCESSING_FIELDS, "signal_processing")
        proc = {k: _number(sp, k, "signal_processing") for k in numeric}
        if legacy:
            proc["wheel_rate_source"] = LEGACY_WHEEL_RATE_SOURCE
            proc["encoder_period_rad"] = ENCODER_PERIOD
        else:
            proc["wheel_rate_source"] = _choice(sp, "wheel_rate_source", WHEEL_RATE_SOURCES,
                                                "signal_processing")
        period, max_step = proc["encoder_period_rad"], proc["max_wheel_speed_rad_s"] * dt
        if period != 0 and period <= 2.0 * max_step:
            raise ValueError("field 'signal_processing.encoder_period_rad': an encoder that wraps "
                             f"every {period:g} rad cannot be unwrapped at up to "
                             f"max_wheel_speed_rad_s × control_period_s = {max_step:g} rad a "
                             "period (need period > 2 × that, or 0: never wraps)")
        switching = dict(PLAIN_SWITCHING)
        if not v1:
            sw = _section(doc, "switching")
            _no_unknown(sw, tuple(SWITCHING_FIELDS), "switching")
            for k, f in SWITCHING_FIELDS.items():
                switching[f] = _number(sw, k, "switching")
        schedule = _schedule(doc) if scheduled else None
        residual = _residual(doc["residual"]) if doc.get("residual") is not None else None
        prov = _provenance(doc.get("provenance", {}))
        return FrozenConfig(
            mode=mode, dt=dt, gains=gains, yaw_gains=yaw, eta_threshold=eta, alpha=alpha,
            robot=robot, torque_limit=limit, filter_time_constant=proc["filter_time_constant_s"],
            mtt_slew_rate=proc["mtt_slew_rate_nm_per_s"],
            max_wheel_speed=proc["max_wheel_speed_rad_s"], fall_angle_deg=proc["fall_angle_deg"],
            provenance=prov, switching=switching,
            wheel_rate_source=proc["wheel_rate_source"], encoder_period=period,
            schedule=schedule, residual=residual,
        )


def paper_config(mode: str = "proposed", robot: RobotParams | None = None) -> FrozenConfig:
    """The paper's controller (§4) as a frozen configuration."""
    robot = RobotParams() if robot is None else robot
    doc = {
        "schema": SCHEMA, "version": VERSION, "mode": mode, "control_period_s": CONTROL_PERIOD,
        "gains": dict(zip(GAIN_NAMES + YAW_GAIN_NAMES, PAPER_GAINS + PAPER_YAW_GAINS)),
        "eta_threshold": PAPER_ETA_THRESHOLD, "alpha": PAPER_ALPHA,
        "robot": {k: float(getattr(robot, k)) for k in ROBOT_FIELDS},
        "torque_limit_nm": float(robot.torque_max),
        "signal_processing": {"filter_time_constant_s": 0.0, "mtt_slew_rate_nm_per_s": MTT_SLEW_RATE,
                              "max_wheel_speed_rad_s": DEFAULT_MAX_WHEEL_SPEED,
                              "fall_angle_deg": FALL_ANGLE_DEG, "wheel_rate_source": "gyro",
                              "encoder_period_rad": ENCODER_PERIOD},
        "switching": {k: PLAIN_SWITCHING[f] for k, f in SWITCHING_FIELDS.items()},
        "gain_schedule": None,
        "provenance": {"twipjax_version": __version__, "git_commit": None, "source": "paper defaults",
                       "loss": None, "seed": None},
    }
    return FrozenConfig.from_dict(doc)


def config_from_params(params, provenance: dict | None = None) -> FrozenConfig:
    """Freeze validated ``ControllerParams`` (from :mod:`twipjax.control.controller`) at T = 0.

    Only attributes are read, so this module still does not import JAX. A gain schedule
    (``params.schedule``) becomes the v4 ``gain_schedule`` (its tables replace the constants).
    """
    rob = params.model
    mode = {v: k for k, v in MODES.items()}[int(params.mode)]
    prov = {"twipjax_version": __version__, "git_commit": None, "source": "unknown", "loss": None,
            "seed": None}
    prov.update(provenance or {})
    sched = params.schedule
    yaw = dict(zip(YAW_GAIN_NAMES, [float(g) for g in params.yaw_gains]))
    if sched is None:
        constants = {"gains": {**dict(zip(GAIN_NAMES, [float(g) for g in params.gains])), **yaw},
                     "eta_threshold": float(params.eta_threshold)}
        schedule = None
    else:
        gains = [[[float(x) for x in cell] for cell in row] for row in sched.gains.tolist()]
        constants = {"gains": yaw}
        schedule = {"speed_knots_m_s": [float(x) for x in sched.speed_knots.tolist()],
                    "friction_knots": [float(x) for x in sched.friction_knots.tolist()],
                    **{name: [[cell[k] for cell in row] for row in gains]
                       for k, name in enumerate(GAIN_NAMES)},
                    "eta_threshold": [[float(x) for x in row]
                                      for row in sched.eta_threshold.tolist()]}
    doc = {
        "schema": SCHEMA, "version": VERSION, "mode": mode, "control_period_s": float(params.dt),
        **constants, "alpha": float(params.alpha),
        "robot": {k: float(getattr(rob, k)) for k in ROBOT_FIELDS},
        "torque_limit_nm": float(rob.torque_max),
        "signal_processing": {
            "filter_time_constant_s": float(params.filter_time_constant),
            "mtt_slew_rate_nm_per_s": float(params.mtt_slew_rate),
            "max_wheel_speed_rad_s": DEFAULT_MAX_WHEEL_SPEED, "fall_angle_deg": FALL_ANGLE_DEG,
            "wheel_rate_source": {v: k for k, v in WHEEL_RATE_SOURCES.items()}[
                int(params.wheel_rate_source)],
            "encoder_period_rad": float(params.encoder_period)},
        "switching": {k: float(getattr(params.switching, f)) for k, f in SWITCHING_FIELDS.items()},
        "gain_schedule": schedule,
        "provenance": prov,
    }
    return FrozenConfig.from_dict(doc)


def config_from_controller(controller, provenance: dict | None = None) -> FrozenConfig:
    """Freeze a :class:`twipjax.control.interface.Controller` at T = 0, for the laws this runtime
    runs (module docstring, "the contract for an arbitrary user controller"):

    * the paper's law (:func:`twipjax.control.controller.paper_law`, any mode and variant; a bare
      ``ControllerParams`` is shorthand for it): :func:`config_from_params`;
    * the residual law (:func:`twipjax.control.residual.residual_controller`): its paper part
      through :func:`config_from_params`, plus the ``residual`` section.

    Any other law is a ``ValueError``: it has no frozen runtime, and its author writes one. The
    law is recognised by its ``init``/``step`` functions and its parameters' type (a wrapper
    around them is another law). JAX is imported here only (the caller holds a Controller).
    """
    import numpy as np

    from twipjax.control.controller import ControllerParams, paper_init, paper_step
    from twipjax.control.interface import Controller
    from twipjax.control.residual import ResidualParams, residual_init, residual_step

    if isinstance(controller, ControllerParams):
        return config_from_params(controller, provenance)
    if not isinstance(controller, Controller):
        raise ValueError(f"config_from_controller: expected a twipjax.control.interface."
                         f"Controller, got {type(controller).__name__}")
    params = controller.params
    if (controller.init, controller.step) == (paper_init, paper_step) \
            and isinstance(params, ControllerParams):
        return config_from_params(params, provenance)
    if (controller.init, controller.step) == (residual_init, residual_step) \
            and isinstance(params, ResidualParams):
        base = config_from_params(params.base, provenance)
        mlp = params.mlp

        def floats(x):
            return [float(v) for v in np.asarray(x, dtype=float).reshape(-1)]

        section = {"features": list(RESIDUAL_FEATURES),
                   "feature_centre": floats(params.feature_centre),
                   "feature_scale": floats(params.feature_scale),
                   "output_scale": float(params.output_scale),
                   "w1": [floats(row) for row in np.asarray(mlp.w1, dtype=float)],
                   "b1": floats(mlp.b1), "w2": floats(mlp.w2), "b2": float(mlp.b2)}
        return FrozenConfig.from_dict({**base.to_dict(), "residual": section})
    raise ValueError(
        f"controller {controller.name!r}: this law has no frozen runtime (FrozenController and the C "
        "header run the paper's law and the paper's law plus the residual MLP only); write its "
        "runtime as twipjax.control.frozen's module docstring describes (the contract for an "
        "arbitrary user controller) and test it against the JAX law with "
        "twipjax.sim.external_loop")


def controller_from_config(config: FrozenConfig, model=None):
    """The JAX :class:`~twipjax.control.interface.Controller` of a frozen configuration, the
    inverse of :func:`config_from_controller`: the paper's law of
    :func:`twipjax.control.controller.params_from_frozen`, or with a ``residual`` section the
    residual law (:func:`twipjax.control.residual.residual_from_frozen`). ``model`` supplies the
    robot fields a file does not hold (default: the paper's robot). Imports JAX."""
    from twipjax.control.controller import paper_law, params_from_frozen
    from twipjax.control.residual import residual_from_frozen

    if not isinstance(config, FrozenConfig):
        raise ValueError(f"expected a FrozenConfig, got {type(config).__name__}")
    if config.residual is not None:
        return residual_from_frozen(config, model)
    return paper_law(params_from_frozen(config, model))


def residual_torque(residual: dict, signals) -> float:
    """Δτ (N·m) of the residual MLP on one period's raw ``signals`` (in
    :data:`~twipjax.control.defaults.RESIDUAL_FEATURES` order): the exact float port of
    :func:`twipjax.control.residual.residual_step`'s ``σ_τ (W₂ tanh(W₁ f + b₁) + b₂)``, summed
    left to right in plain loops (as the C header; ``sum`` of floats is compensated from Python
    3.12 on, so it is not used)."""
    centre, scale = residual["feature_centre"], residual["feature_scale"]
    f = [(x - c) * k for x, c, k in zip(signals, centre, scale)]
    out = 0.0
    for row, b, w in zip(residual["w1"], residual["b1"], residual["w2"]):
        acc = 0.0
        for wk, fk in zip(row, f):
            acc += wk * fk
        out += w * math.tanh(acc + b)
    return residual["output_scale"] * (out + residual["b2"])


def unwrap_increment(delta: float, period: float) -> float:
    """The exact float port of :func:`twipjax.control.controller.unwrap_increment`.

    A non-finite quotient is passed through as C's ``floor`` does (``floor(±inf) = ±inf``), so
    the result is non-finite and the caller faults, instead of ``math.floor`` raising."""
    if period > 0:
        q = delta / period + 0.5
        if not math.isfinite(q):
            return delta - period * q
        return delta - period * math.floor(q)
    return delta


def knot_cell(knots: tuple, x: float) -> tuple:
    """The exact float port of :func:`twipjax.control.schedule.knot_cell`: ``(i, i1, t)``.

    Clamped to the knot range; ``i`` counts the interior knots ``<= x`` (a NaN gives cell 0 and
    t = NaN, as in JAX and C; the runtime then faults on the non-finite gains)."""
    n = len(knots)
    if n == 1:
        return 0, 0, 0.0
    xc = knots[0] if x < knots[0] else x
    xc = knots[n - 1] if xc > knots[n - 1] else xc
    i = 0
    for j in range(1, n - 1):
        if knots[j] <= xc:
            i += 1
    return i, i + 1, (xc - knots[i]) / (knots[i + 1] - knots[i])


def bilinear(table: tuple, i: int, i1: int, j: int, j1: int, tv: float, tm: float) -> float:
    """The exact float port of :func:`twipjax.control.schedule.interpolate` on one S × M table."""
    a = (1.0 - tv) * table[i][j] + tv * table[i1][j]
    b = (1.0 - tv) * table[i][j1] + tv * table[i1][j1]
    return (1.0 - tm) * a + tm * b


def schedule_tables(config: FrozenConfig) -> dict:
    """The gain schedule the runtime and the C header run: the file's, or for constant gains a
    1×1 table at V = 0, μ̂ = 0 (which is the constant law exactly)."""
    if config.schedule is not None:
        return config.schedule
    return {"speed_knots_m_s": (0.0,), "friction_knots": (0.0,),
            **{k: ((g,),) for k, g in zip(GAIN_NAMES, config.gains)},
            "eta_threshold": ((config.eta_threshold,),)}


def _step(x: float) -> float:
    return 1.0 if x > 0 else 0.0


def switch_gate(indicator, threshold, gate_prev, release_ratio, blend_width):
    """The exact (T = 0) gate of :func:`twipjax.control.controller.limiter_gate`, in floats."""
    x = indicator - threshold
    above = _step(x)
    hold = _step(threshold - indicator) - _step(release_ratio * threshold - indicator)
    if blend_width > 0:
        y = x / blend_width - 0.5
        ramp = 0.5 + (y - max(y - 0.5, 0.0) + max(-y - 0.5, 0.0))
    else:
        ramp = 1.0
    return above * ramp + hold * gate_prev


class FrozenController:
    """The exact (T = 0) controller, one ``step`` per control period (see the module docstring)."""

    def __init__(self, config: FrozenConfig):
        if not isinstance(config, FrozenConfig):
            raise ValueError(f"expected a FrozenConfig, got {type(config).__name__}")
        try:  # a FrozenConfig built by hand gets the loader's checks too
            config = FrozenConfig.from_dict(config.to_dict())
        except (TypeError, AttributeError, KeyError) as e:
            raise ValueError(f"malformed FrozenConfig: {e}") from None
        self.config = config
        c = config
        self._mode = MODES[c.mode]
        self._from_gyro = c.wheel_rate_source == "gyro"
        self._beta = c.dt / (c.filter_time_constant + c.dt)
        rob = c.robot
        self._k = 2.0 * rob["J_wheel"] / (c.alpha * (rob["m_body"] + 2.0 * rob["m_wheel"]) * rob["r"])
        self._max_step = c.max_wheel_speed * c.dt
        self._fall = math.radians(c.fall_angle_deg)
        sw = c.switching
        self._beta_ind = c.dt / (sw["indicator_time_constant"] + c.dt)
        self._beta_mu = c.dt / (sw["friction_time_constant"] + c.dt)
        m_t = rob["m_body"] + 2.0 * rob["m_wheel"]
        self._weight = m_t * rob["g"]
        self._demand_norm = (m_t * rob["r"] ** 2 + 2.0 * rob["J_wheel"]) * rob["wheel_acc_max"]
        tables = schedule_tables(c)
        self._speed_knots, self._friction_knots = (tables[k] for k in SCHEDULE_KNOTS)
        self._tables = tuple(tables[k] for k in SCHEDULE_TABLES)
        self._residual = c.residual
        self.reset()

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def paper(cls, mode: str = "proposed", robot: RobotParams | None = None) -> FrozenController:
        """The paper's controller (§4) as a runtime: :func:`paper_config` of ``mode`` (``"pid"``,
        ``"mtte"`` or ``"proposed"``) and ``robot`` (the paper's robot when None)."""
        return cls(paper_config(mode, robot))

    @classmethod
    def from_dict(cls, doc: Any) -> FrozenController:
        """A runtime for a parsed document of any readable version (see
        :meth:`FrozenConfig.from_dict`); an invalid one is a ``ValueError`` naming the field."""
        return cls(FrozenConfig.from_dict(doc))

    @classmethod
    def load(cls, path: str | Path) -> FrozenController:
        """Load and validate a JSON file (never pickle)."""
        return cls.from_dict(read_json(path))

    def save(self, path: str | Path) -> Path:
        """Write the configuration atomically."""
        return atomic_write_json(path, self.config.to_dict())

    # -- runtime ------------------------------------------------------------------------------
    def reset(self, wheel_rate_left: float = 0.0, wheel_rate_right: float = 0.0):
        """Forget all memory and clear a latched fault; the next ``step`` initialises the filters.

        ``wheel_rate_left/right``: rad/s, the wheels' absolute rates at the first step (0 at rest);
        a non-finite value is a ``ValueError`` (this is set-up, not the real-time path)."""
        rates = []
        for name, x in (("wheel_rate_left", wheel_rate_left), ("wheel_rate_right", wheel_rate_right)):
            try:
                x = float(x)
            except (TypeError, ValueError, OverflowError):
                raise ValueError(f"{name}: expected a real number, got {x!r}") from None
            if not math.isfinite(x) or abs(x) > self.config.max_wheel_speed:
                raise ValueError(f"{name}: must be finite and within ±max_wheel_speed_rad_s "
                                 f"({self.config.max_wheel_speed:g}), got {x}")
            rates.append(x)
        self._started = False
        self._init_rates = tuple(rates)
        self.fault = None
        self.last_info: dict = {}

    def _start(self, wl, wr, pitch, pitch_rate):
        dt = self.config.dt
        rl, rr = self._init_rates
        self._enc = [wl - dt * (rl - pitch_rate), wr - dt * (rr - pitch_rate)]
        self._pitch = pitch - dt * pitch_rate
        self._rate = [rl, rr]
        self._wheel_acc = [0.0, 0.0]
        self._pitch_rate = pitch_rate
        self._pitch_acc = 0.0
        self._chassis_acc = 0.0
        self._vel_int = 0.0
        self._yaw_int = 0.0
        self._indicator = 0.0
        self._gate = 0.0
        self._mu = 0.0
        self._started = True

    def _trip(self, reason: str):
        self.fault = reason
        self.last_info = {"fault": reason, "u_pitch": 0.0, "u_vel": 0.0, "tau": 0.0,
                          "tau_max": 0.0, "eta": (0.0, 0.0), "limiter": 0.0, "residual": 0.0}
        return 0.0, 0.0

    def step(self, v_ref, yaw_rate_ref, wheel_angle_left, wheel_angle_right, pitch, pitch_rate,
             yaw_rate, imu_ax, imu_az, torque_left, torque_right):
        """One control period, called every ``control_period_s``; returns ``(tau_left, tau_right)``.

        Inputs (floats, SI units; read them in this order every period, sampled together):

        ==========================  ============================================================
        ``v_ref``                   m/s, chassis speed set-point, forward positive
        ``yaw_rate_ref``            rad/s, yaw-rate set-point, counter-clockwise from above
        ``wheel_angle_left/right``  rad, each wheel's encoder **relative to the body** (the motor
                                    stator is on the pendulum): φ_i − θ, positive when the wheel
                                    rolls the robot forward. Counts × 2π / CPR; it may wrap
                                    (absolute encoder) or overflow (counter): increments are
                                    unwrapped modulo ``encoder_period_rad`` (2π by default), so
                                    a wrap never trips the encoder fault. Only increments are
                                    used: any offset is harmless.
        ``pitch``                   rad, attitude (e.g. complementary filter), **forward lean
                                    positive**, 0 upright
        ``pitch_rate``              rad/s, gyro pitch rate, d(pitch)/dt in the same sign
        ``yaw_rate``                rad/s, gyro yaw rate, counter-clockwise from above
        ``imu_ax``, ``imu_az``      m/s², accelerometer at ``l_imu`` above the axle in the
                                    paper's eq. (7) convention: body x forward, z up the body
                                    axis; upright at rest ``ax = 0``, ``az = −g``. A physical
                                    accelerometer's specific force f maps to it by
                                    ``ax = f_x + 2 g sinθ``, ``az = f_z − 2 g cosθ``.
        ``torque_left/right``       N·m, measured motor torque at the wheel (current × K_t ×
                                    gear × efficiency) of the *previous* command, positive
                                    driving forward
        ==========================  ============================================================

        The wheel rate is ``ω = Δφ_rel / dt + pitch_rate`` (``wheel_rate_source`` "gyro", the
        default) or ``(Δφ_rel + Δpitch) / dt`` ("pitch_difference", files of versions 1–2).
        Outputs: wheel torque commands (left, right), N·m, positive driving forward, always finite
        and within ``±torque_limit_nm``. ``last_info`` holds the internal signals (with a residual,
        ``tau`` is τ + Δτ and ``residual`` is Δτ, N·m); a fault
        latches zero torque until :meth:`reset`, with its reason in ``fault`` (C code in
        parentheses): a non-numeric or non-finite input or wheel rate (1), |pitch| >
        ``fall_angle_deg`` (2), |ω| > ``max_wheel_speed_rad_s`` (3), or a non-finite
        intermediate, such as an integrator or an estimate overflowing on finite but huge
        inputs (4). ``step`` never raises.
        """
        inputs = (v_ref, yaw_rate_ref, wheel_angle_left, wheel_angle_right, pitch, pitch_rate,
                  yaw_rate, imu_ax, imu_az, torque_left, torque_right)
        if self.fault is not None:
            return self._trip(self.fault)
        try:
            values = [float(x) for x in inputs]
        except (TypeError, ValueError, OverflowError):
            return self._trip("non-numeric input")
        if not all(math.isfinite(x) for x in values):
            return self._trip("non-finite input")
        (v_ref, yaw_rate_ref, wl, wr, pitch, pitch_rate, yaw_rate, ax, az, tl, tr) = values
        if abs(pitch) > self._fall:
            return self._trip("pitch beyond the fall angle")
        try:
            return self._law(v_ref, yaw_rate_ref, wl, wr, pitch, pitch_rate, yaw_rate, ax, az, tl, tr)
        except (ArithmeticError, ValueError):  # a safety net: the law is written not to raise
            return self._trip(NON_FINITE_INTERMEDIATE)

    def _law(self, v_ref, yaw_rate_ref, wl, wr, pitch, pitch_rate, yaw_rate, ax, az, tl, tr):
        """The control law on finite inputs within the fall angle (``step`` checked them)."""
        if not self._started:
            self._start(wl, wr, pitch, pitch_rate)
        c, rob = self.config, self.config.robot
        dt, beta, r = c.dt, self._beta, rob["r"]
        enc = (wl, wr)
        d_enc = [unwrap_increment(enc[i] - self._enc[i], c.encoder_period) for i in range(2)]
        if self._from_gyro:
            rate = [d_enc[i] / dt + pitch_rate for i in range(2)]
        else:
            rate = [(d_enc[i] + (pitch - self._pitch)) / dt for i in range(2)]
        for w in rate:  # the C port's order: wheel by wheel
            if not math.isfinite(w):
                return self._trip("non-finite wheel rate")
            if abs(w) * dt > self._max_step:
                return self._trip("encoder jump")

        wacc = [self._wheel_acc[i] + beta * ((rate[i] - self._rate[i]) / dt - self._wheel_acc[i])
                for i in range(2)]
        pacc_raw = (pitch_rate - self._pitch_rate) / dt
        pacc = self._pitch_acc + beta * (pacc_raw - self._pitch_acc)
        s, co = math.sin(pitch), math.cos(pitch)
        vdot_raw = ax * co + az * s - rob["l_imu"] * (pacc_raw * co - (pitch_rate * pitch_rate) * s)
        cacc = self._chassis_acc + beta * (vdot_raw - self._chassis_acc)
        norm = r * rob["wheel_acc_max"]
        eta = (abs(cacc - r * wacc[0]) / norm, abs(cacc - r * wacc[1]) / norm)

        force = ((tl + tr) - 2.0 * rob["J_wheel"] * ((wacc[0] + wacc[1]) / 2.0)) / r  # eq. (10)
        pendulum = rob["m_body"] * rob["l"] * ((pitch_rate * pitch_rate) * s - pacc * co)
        tau_max = (self._k + r) * force + self._k * pendulum  # eq. (12)
        sw = c.switching
        normal = self._weight - rob["m_body"] * rob["l"] * (s * pacc + co * (pitch_rate * pitch_rate))
        normal = max(normal, 0.1 * self._weight)
        mu = self._mu + self._beta_mu * (abs(force) / normal - self._mu)

        v_wheel = r * ((rate[0] + rate[1]) / 2.0)
        i, i1, tv = knot_cell(self._speed_knots, v_wheel)  # the gain schedule at (V, μ̂)
        j, j1, tm = knot_cell(self._friction_knots, mu)
        kp_th, kd_th, kp_v, ki_v, eta_star = (bilinear(t, i, i1, j, j1, tv, tm)
                                              for t in self._tables)
        e_v = v_ref - v_wheel
        vel_int = self._vel_int + dt * e_v
        u_pitch = kp_th * (0.0 - pitch) + kd_th * (0.0 - pitch_rate)
        u_vel_cmd = kp_v * e_v + ki_v * vel_int
        e_yaw = yaw_rate_ref - yaw_rate
        yaw_int = self._yaw_int + dt * e_yaw
        u_yaw = c.yaw_gains[0] * e_yaw + c.yaw_gains[1] * yaw_int

        if sw["indicator_time_constant"] > 0:
            indicator = self._indicator + self._beta_ind * (max(eta) - self._indicator)
        else:
            indicator = max(eta)
        demand = abs(u_vel_cmd) / self._demand_norm
        threshold = eta_star + sw["friction_gain"] * mu + sw["demand_gain"] * demand
        mtte = self._mode == MODES["mtte"]
        if self._mode == MODES["pid"]:
            gate = 0.0
        elif mtte:
            gate = 1.0
        else:
            gate = switch_gate(indicator, threshold, self._gate, sw["release_ratio"],
                               sw["blend_width"])
        limited_input = u_pitch + u_vel_cmd if mtte else u_vel_cmd
        bound = abs(tau_max) + c.mtt_slew_rate * dt
        clipped = limited_input - max(limited_input - bound, 0.0) + max(-limited_input - bound, 0.0)
        limited = gate * clipped + (1.0 - gate) * limited_input
        tau = limited if mtte else u_pitch + limited
        if self._residual is None:
            residual, total = 0.0, tau
        else:  # τ' = τ + Δτ, before the split and the clip (twipjax.control.residual)
            residual = residual_torque(self._residual, (pitch, pitch_rate, e_v, vel_int, indicator,
                                                        gate, tau_max, tau))
            total = tau + residual
        lim = c.torque_limit
        tau_l = min(max(0.5 * (total - u_yaw), -lim), lim)
        tau_r = min(max(0.5 * (total + u_yaw), -lim), lim)

        if not all(map(math.isfinite, (*rate, *wacc, pacc, cacc, *eta, vel_int, yaw_int, u_pitch,
                                       u_vel_cmd, u_yaw, force, pendulum, tau_max, indicator, mu,
                                       threshold, gate, tau, kp_th, kd_th, kp_v, ki_v, eta_star,
                                       residual, total))):
            return self._trip(NON_FINITE_INTERMEDIATE)
        self._enc = list(enc)
        self._pitch = pitch
        self._rate = rate
        self._wheel_acc = wacc
        self._pitch_rate = pitch_rate
        self._pitch_acc = pacc
        self._chassis_acc = cacc
        self._vel_int = vel_int
        self._yaw_int = yaw_int
        self._indicator = indicator
        self._gate = gate
        self._mu = mu
        self.last_info = {
            "fault": None, "u_pitch": u_pitch, "u_vel": tau - u_pitch, "tau": total,
            "residual": residual,
            "tau_max": tau_max, "eta": eta, "limiter": gate, "u_yaw": u_yaw, "v_wheel": v_wheel,
            "threshold": threshold, "indicator": indicator, "friction_estimate": mu,
            "gains": (kp_th, kd_th, kp_v, ki_v), "eta_star": eta_star,
        }
        return tau_l, tau_r
