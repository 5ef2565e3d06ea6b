"""C99 port of the frozen controller: :func:`c_header` renders a header-only ``twip_controller.h``.

The generated code has no heap allocation and uses nothing beyond ``math.h``. It
holds the frozen parameters as constants and mirrors
:class:`twipjax.control.frozen.FrozenController` operation by operation (the tests compile it and
check it against the Python runtime, bit for bit on recorded sequences)::

    twip_state s;  twip_inputs in;  twip_outputs out;
    twip_reset(&s, 0.0, 0.0);                 /* initial wheel rates, rad/s */
    ... fill in ... ;  twip_step(&s, &in, &out);   /* out.torque[0..1]: left, right, N·m */

The four longitudinal gains and η* are read every period from the gain schedule's tables
(``TWIP_SCHEDULE[gain][speed knot][friction knot]``, gains in the order K_P_theta, K_D_theta,
K_P_v, K_I_v, eta*) at the period's V = r ω̄ and μ̂, with the interpolation of
:mod:`twipjax.control.schedule`; a constant file becomes a 1×1 table (the constant law exactly).

A frozen ``residual`` MLP (:mod:`twipjax.control.residual`) becomes constant arrays
(``TWIP_W1[TWIP_N_HIDDEN][TWIP_N_FEATURES]``, ``TWIP_B1``, ``TWIP_W2``, ``TWIP_B2``, the feature
centre and scale, ``TWIP_OUTPUT_SCALE``) and a loop in ``twip_step`` that adds Δτ to τ before the
split and the clip (``out.residual`` holds Δτ, ``out.tau`` the sum); a file without one renders
exactly as before the residual existed.

Precision: ``TWIP_REAL`` (every constant, state and intermediate) is ``double`` unless defined
before the include; ``-DTWIP_REAL=float`` builds the single-precision runtime for an MCU's FPU
(``TWIP_SIN``/``TWIP_COS``/``TWIP_FABS``, and ``TWIP_TANH`` of a residual, become
``sinf``/``cosf``/``fabsf``/``tanhf``; literals are typed by
``TWIP_C``; it compiles clean under ``-Wdouble-promotion -Wconversion``). The encoder angles,
their last readings and their increments are ``TWIP_ANGLE`` = ``double`` in every build, so the
unwrapping stays exact far from zero; each increment is converted to ``TWIP_REAL`` once it is
small.

``out.fault`` is 0, or latched until ``twip_reset``: 1 non-finite input (or wheel rate), 2 pitch
beyond the fall angle, 3 encoder jump (a reconstructed wheel speed above ``max_wheel_speed``;
an encoder wrap is unwrapped first), 4 a non-finite intermediate (finite but huge inputs that
overflow an estimate or an integrator). ``twip_step`` never returns a non-finite torque or one
beyond ``TWIP_TORQUE_LIMIT``. The fault codes are ``frozen.FAULT_CODES``. Provenance text
enters the header's comment with every character outside printable ASCII, and ``*/``, replaced,
so no frozen file can inject code. This module only renders text; it does no I/O and does not
import JAX.
"""

from __future__ import annotations

import math

from twipjax.control.defaults import MODES
from twipjax.control.frozen import (
    RESIDUAL_FEATURES,
    SCHEDULE_KNOTS,
    SCHEDULE_TABLES,
    FrozenConfig,
    schedule_tables,
)


def _c(x: float) -> str:
    return repr(float(x))


def _comment_text(value) -> str:
    """``str(value)`` safe inside a C block comment: printable ASCII only, no ``*/``."""
    text = "".join(ch if " " <= ch <= "~" else "?" for ch in str(value))
    return text.replace("*/", "*?")


def _c_array(values, real: bool = False) -> str:
    """A C initialiser list; ``real``: each number as ``TWIP_C(x)`` (of type ``TWIP_REAL``)."""
    if isinstance(values, (tuple, list)):
        return "{" + ", ".join(_c_array(v, real) for v in values) + "}"
    return f"TWIP_C({_c(values)})" if real else _c(values)


def _residual_parts(config: FrozenConfig) -> dict:
    """The header's text for the residual MLP (module docstring), each piece empty without one (so
    a file without a residual renders exactly as before the residual existed)."""
    res = config.residual
    if res is None:
        return dict.fromkeys(("kind", "tanh", "constants", "output", "trip", "declarations",
                              "step", "checked", "u_vel"), "")
    hidden, n_checked = len(res["b1"]), 28
    rows = ",\n    ".join(_c_array(row, True) for row in res["w1"])
    constants = "\n".join([
        "",
        "/* the residual MLP (twipjax.control.residual): f = (s - centre) * scale over the features",
        " * " + ", ".join(RESIDUAL_FEATURES) + ";",
        " * Delta tau = OUTPUT_SCALE * (W2 . tanh(W1 f + B1) + B2), N*m, added to tau before the split */",
        f"#define TWIP_N_FEATURES {len(RESIDUAL_FEATURES)}",
        f"#define TWIP_N_HIDDEN {hidden}",
        "static const TWIP_REAL TWIP_FEATURE_CENTRE[TWIP_N_FEATURES] = "
        f"{_c_array(res['feature_centre'], True)};",
        "static const TWIP_REAL TWIP_FEATURE_SCALE[TWIP_N_FEATURES] = "
        f"{_c_array(res['feature_scale'], True)};",
        f"static const TWIP_REAL TWIP_OUTPUT_SCALE = TWIP_C({_c(res['output_scale'])});  /* N*m */",
        f"static const TWIP_REAL TWIP_W1[TWIP_N_HIDDEN][TWIP_N_FEATURES] = {{\n    {rows}}};",
        f"static const TWIP_REAL TWIP_B1[TWIP_N_HIDDEN] = {_c_array(res['b1'], True)};",
        f"static const TWIP_REAL TWIP_W2[TWIP_N_HIDDEN] = {_c_array(res['w2'], True)};",
        f"static const TWIP_REAL TWIP_B2 = TWIP_C({_c(res['b2'])});"])
    step = """
    /* the residual MLP: tau' = tau + Delta tau (the same order of operations as the runtime) */
    feat[0] = in->pitch; feat[1] = in->pitch_rate; feat[2] = e_v; feat[3] = vel_int;
    feat[4] = indicator; feat[5] = gate; feat[6] = tau_max; feat[7] = tau;
    for (kf = 0; kf < TWIP_N_FEATURES; ++kf)
        feat[kf] = (feat[kf] - TWIP_FEATURE_CENTRE[kf]) * TWIP_FEATURE_SCALE[kf];
    mlp = TWIP_C(0.0);
    for (jh = 0; jh < TWIP_N_HIDDEN; ++jh) {
        hidden = TWIP_C(0.0);
        for (kf = 0; kf < TWIP_N_FEATURES; ++kf) hidden += TWIP_W1[jh][kf] * feat[kf];
        mlp += TWIP_W2[jh] * TWIP_TANH(hidden + TWIP_B1[jh]);
    }
    residual = TWIP_OUTPUT_SCALE * (mlp + TWIP_B2);
    tau_paper = tau;
    tau = tau_paper + residual;"""
    return {
        "kind": f", residual MLP ({hidden} hidden units)",
        "tanh": ("\n#define TWIP_TANH tanhf", "\n#define TWIP_TANH tanh"),
        "constants": constants,
        "output": "\n    TWIP_REAL residual;                  /* N*m, the MLP's Delta tau (in tau) */",
        "trip": "\n    out->residual = TWIP_C(0.0);",
        "declarations": "\n    TWIP_REAL feat[TWIP_N_FEATURES], hidden, mlp, residual, tau_paper;"
                        "\n    int jh, kf;",
        "step": step,
        "checked": (n_checked, ", tau_paper, residual"),
        "u_vel": "\n    out->residual = residual;",
    }


def c_header(config: FrozenConfig) -> str:
    """The header text for one frozen configuration (validated again, as the runtime does)."""
    if not isinstance(config, FrozenConfig):
        raise ValueError(f"expected a FrozenConfig, got {type(config).__name__}")
    try:  # a FrozenConfig built by hand gets the loader's checks too
        config = FrozenConfig.from_dict(config.to_dict())
    except (TypeError, AttributeError, KeyError) as e:
        raise ValueError(f"malformed FrozenConfig: {e}") from None
    rob = config.robot
    sw = config.switching
    m_t = rob["m_body"] + 2.0 * rob["m_wheel"]
    k = 2.0 * rob["J_wheel"] / (config.alpha * (rob["m_body"] + 2.0 * rob["m_wheel"]) * rob["r"])
    consts = {
        "TWIP_DT": config.dt,
        "TWIP_BETA": config.dt / (config.filter_time_constant + config.dt),
        "TWIP_K_P_YAW": config.yaw_gains[0], "TWIP_K_I_YAW": config.yaw_gains[1],
        "TWIP_R": rob["r"], "TWIP_J_WHEEL": rob["J_wheel"], "TWIP_M_BODY": rob["m_body"],
        "TWIP_L": rob["l"], "TWIP_L_IMU": rob["l_imu"], "TWIP_WHEEL_ACC_MAX": rob["wheel_acc_max"],
        "TWIP_MTT_K": k,
        "TWIP_SLEW_HEADROOM": config.mtt_slew_rate * config.dt,
        "TWIP_TORQUE_LIMIT": config.torque_limit,
        "TWIP_MAX_STEP": config.max_wheel_speed * config.dt,
        "TWIP_FALL_ANGLE": math.radians(config.fall_angle_deg),
        "TWIP_BETA_INDICATOR": config.dt / (sw["indicator_time_constant"] + config.dt),
        "TWIP_INDICATOR_FILTERED": 1.0 if sw["indicator_time_constant"] > 0 else 0.0,
        "TWIP_BETA_FRICTION": config.dt / (sw["friction_time_constant"] + config.dt),
        "TWIP_WEIGHT": m_t * rob["g"],
        "TWIP_DEMAND_NORM": (m_t * rob["r"] ** 2 + 2.0 * rob["J_wheel"]) * rob["wheel_acc_max"],
        "TWIP_FRICTION_GAIN": sw["friction_gain"],
        "TWIP_DEMAND_GAIN": sw["demand_gain"],
        "TWIP_RELEASE_RATIO": sw["release_ratio"],
        "TWIP_BLEND_WIDTH": sw["blend_width"],
        "TWIP_WHEEL_RATE_FROM_GYRO": 1.0 if config.wheel_rate_source == "gyro" else 0.0,
        "TWIP_ENCODER_PERIOD": config.encoder_period,
    }
    lines = "\n".join(f"static const TWIP_REAL {name} = TWIP_C({_c(v)});"
                      for name, v in consts.items() if name != "TWIP_ENCODER_PERIOD")
    lines += f"\nstatic const double TWIP_ENCODER_PERIOD = {_c(consts['TWIP_ENCODER_PERIOD'])};"
    tables = schedule_tables(config)
    speed, friction = (tables[k] for k in SCHEDULE_KNOTS)
    schedule = "\n".join([
        f"#define TWIP_N_SPEED {len(speed)}",
        f"#define TWIP_N_FRICTION {len(friction)}",
        f"static const TWIP_REAL TWIP_SPEED_KNOTS[TWIP_N_SPEED] = {_c_array(speed, True)};  /* m/s */",
        f"static const TWIP_REAL TWIP_FRICTION_KNOTS[TWIP_N_FRICTION] = {_c_array(friction, True)};",
        "/* [K_P_theta, K_D_theta, K_P_v, K_I_v, eta*][speed knot][friction knot] */",
        "static const TWIP_REAL TWIP_SCHEDULE[5][TWIP_N_SPEED][TWIP_N_FRICTION] = "
        + _c_array(tuple(tables[k] for k in SCHEDULE_TABLES), True) + ";"])
    kind = (f"gain schedule {len(speed)}x{len(friction)} over (V, mu)" if config.schedule
            is not None else "constant gains (a 1x1 table)")
    mlp = _residual_parts(config)
    kind += mlp["kind"]
    tanh_f, tanh_d = mlp["tanh"] or ("", "")
    n_checked, more_checked = mlp["checked"] or (26, "")
    tau_paper = "tau_paper" if config.residual is not None else "tau"
    prov = {k: _comment_text(v) for k, v in config.provenance.items()}
    return f"""/* twip_controller.h -- generated by twipjax {prov.get('twipjax_version')} (do not edit).
 * Frozen exact controller, mode '{config.mode}', {kind}, source: {prov.get('source')},
 * git commit: {prov.get('git_commit')}, seed: {prov.get('seed')}, loss: {prov.get('loss')}.
 * Header-only C99, no heap, math.h only. Units: m, s, rad, N*m. Pitch forward lean
 * positive; wheel angles (encoder, relative to the body) and torques positive rolling forward;
 * yaw counter-clockwise from above positive; IMU accelerations in the paper's eq. (7) convention.
 * Wheel rate: {'encoder increment / dt + gyro pitch rate' if config.wheel_rate_source == 'gyro'
               else '(encoder increment + pitch increment) / dt'}; encoder increments unwrapped
 * modulo TWIP_ENCODER_PERIOD rad (0: none), so an encoder that wraps never trips fault 3.
 * Precision: TWIP_REAL is double unless defined before the include (-DTWIP_REAL=float for an MCU
 * with a single-precision FPU). The encoder angles, their last readings and their increments are
 * double in every build (TWIP_ANGLE), so unwrapping stays exact after many revolutions; each
 * increment is converted to TWIP_REAL once it is small.
 * The inputs are documented field by field in twip_inputs below and, at length, in
 * twipjax.control.frozen.FrozenController.step.
 */
#ifndef TWIP_CONTROLLER_H
#define TWIP_CONTROLLER_H
#include <math.h>
#ifndef TWIP_REAL
#define TWIP_REAL double
#endif
#define TWIP_ANGLE double
#define TWIP_C(x) ((TWIP_REAL)(x))
#define TWIP_PASTE2_(a, b) a##b
#define TWIP_PASTE_(a, b) TWIP_PASTE2_(a, b)
#define TWIP_KIND_float 1
#define TWIP_KIND_double 2
#if TWIP_PASTE_(TWIP_KIND_, TWIP_REAL) == 1
#define TWIP_SIN sinf
#define TWIP_COS cosf
#define TWIP_FABS fabsf{tanh_f}
#elif TWIP_PASTE_(TWIP_KIND_, TWIP_REAL) == 2
#define TWIP_SIN sin
#define TWIP_COS cos
#define TWIP_FABS fabs{tanh_d}
#else
#error "TWIP_REAL must be float or double"
#endif

#define TWIP_MODE_PID {MODES['pid']}
#define TWIP_MODE_MTTE {MODES['mtte']}
#define TWIP_MODE_PROPOSED {MODES['proposed']}
#define TWIP_MODE {MODES[config.mode]}

{lines}
{schedule}{mlp["constants"]}

typedef struct {{
    int started, fault;
    TWIP_REAL init_rate[2];
    TWIP_ANGLE enc[2];                   /* last encoder readings */
    TWIP_REAL pitch, rate[2], wheel_acc[2];   /* last pitch reading, wheel rates and accelerations */
    TWIP_REAL pitch_rate, pitch_acc, chassis_acc, vel_int, yaw_int;
    TWIP_REAL indicator, gate, friction;   /* switch memory: filtered eta, last gate, mu estimate */
}} twip_state;

typedef struct {{
    TWIP_REAL v_ref, yaw_rate_ref;       /* m/s, rad/s */
    TWIP_ANGLE wheel_angle[2];           /* encoders (left, right), rad, RELATIVE to the body
                                            (phi_i - theta), may wrap modulo TWIP_ENCODER_PERIOD */
    TWIP_REAL pitch, pitch_rate, yaw_rate;  /* rad (forward lean +), rad/s (gyro), rad/s (CCW +) */
    TWIP_REAL imu_ax, imu_az;            /* m/s^2, eq. (7): upright at rest ax = 0, az = -g */
    TWIP_REAL torque[2];                 /* measured motor torques of the last command, N*m */
}} twip_inputs;

typedef struct {{
    TWIP_REAL torque[2];                 /* commands (left, right), N*m */
    TWIP_REAL u_pitch, u_vel, tau, tau_max, eta[2], limiter;
    TWIP_REAL threshold, indicator, friction_estimate;{mlp["output"]}
    int fault;
}} twip_outputs;

static inline TWIP_REAL twip_pos_(TWIP_REAL x) {{ return x > TWIP_C(0.0) ? x : TWIP_C(0.0); }}
static inline TWIP_REAL twip_h_(TWIP_REAL x) {{ return x > TWIP_C(0.0) ? TWIP_C(1.0) : TWIP_C(0.0); }}
static inline TWIP_REAL twip_sat_(TWIP_REAL x) {{
    TWIP_REAL y = x > -TWIP_TORQUE_LIMIT ? x : -TWIP_TORQUE_LIMIT;
    return y < TWIP_TORQUE_LIMIT ? y : TWIP_TORQUE_LIMIT;
}}

/* cell of x on n strictly increasing knots, clamped (twipjax.control.schedule.knot_cell) */
static inline void twip_cell_(const TWIP_REAL *knots, int n, TWIP_REAL x, int *i, int *i1,
                              TWIP_REAL *t) {{
    TWIP_REAL xc;
    int j;
    if (n == 1) {{ *i = *i1 = 0; *t = TWIP_C(0.0); return; }}
    xc = x < knots[0] ? knots[0] : x;
    xc = xc > knots[n - 1] ? knots[n - 1] : xc;
    *i = 0;
    for (j = 1; j < n - 1; ++j) {{
        if (knots[j] <= xc) *i += 1;
    }}
    *i1 = *i + 1;
    *t = (xc - knots[*i]) / (knots[*i1] - knots[*i]);
}}

static inline TWIP_REAL twip_bilinear_(int k, int i, int i1, int j, int j1, TWIP_REAL tv,
                                       TWIP_REAL tm) {{
    TWIP_REAL a = (TWIP_C(1.0) - tv) * TWIP_SCHEDULE[k][i][j] + tv * TWIP_SCHEDULE[k][i1][j];
    TWIP_REAL b = (TWIP_C(1.0) - tv) * TWIP_SCHEDULE[k][i][j1] + tv * TWIP_SCHEDULE[k][i1][j1];
    return (TWIP_C(1.0) - tm) * a + tm * b;
}}

/* an encoder increment, unwrapped modulo TWIP_ENCODER_PERIOD: double in every build */
static inline TWIP_ANGLE twip_unwrap_(TWIP_ANGLE d) {{
    if (TWIP_ENCODER_PERIOD > 0.0) return d - TWIP_ENCODER_PERIOD * floor(d / TWIP_ENCODER_PERIOD + 0.5);
    return d;
}}

static inline void twip_reset(twip_state *s, TWIP_REAL rate_left, TWIP_REAL rate_right) {{
    int i;
    for (i = 0; i < 2; ++i) {{
        s->enc[i] = 0.0;
        s->rate[i] = s->wheel_acc[i] = TWIP_C(0.0);
    }}
    s->pitch = TWIP_C(0.0);
    s->pitch_rate = s->pitch_acc = s->chassis_acc = s->vel_int = s->yaw_int = TWIP_C(0.0);
    s->indicator = s->gate = s->friction = TWIP_C(0.0);
    s->started = 0;
    s->fault = 0;
    s->init_rate[0] = rate_left;
    s->init_rate[1] = rate_right;
}}

static inline void twip_trip_(twip_state *s, twip_outputs *out, int code) {{
    s->fault = code;
    out->fault = code;
    out->torque[0] = out->torque[1] = TWIP_C(0.0);
    out->u_pitch = out->u_vel = out->tau = out->tau_max = out->limiter = TWIP_C(0.0);
    out->eta[0] = out->eta[1] = TWIP_C(0.0);{mlp["trip"]}
}}

static inline int twip_inputs_finite_(const twip_inputs *in) {{
    return isfinite(in->v_ref) && isfinite(in->yaw_rate_ref) && isfinite(in->wheel_angle[0])
        && isfinite(in->wheel_angle[1]) && isfinite(in->pitch) && isfinite(in->pitch_rate)
        && isfinite(in->yaw_rate) && isfinite(in->imu_ax) && isfinite(in->imu_az)
        && isfinite(in->torque[0]) && isfinite(in->torque[1]);
}}

static inline void twip_step(twip_state *s, const twip_inputs *in, twip_outputs *out) {{
    TWIP_REAL d_enc[2], rate[2], wacc[2], eta[2];
    TWIP_REAL pacc_raw, pacc, sn, co, vdot_raw, cacc, norm, v_wheel, e_v, vel_int, u_pitch, u_vel_cmd;
    TWIP_REAL e_yaw, yaw_int, u_yaw, force, pendulum, tau_max, gate, limited_input, bound, clipped;
    TWIP_REAL limited, tau, indicator, friction, demand, threshold, normal;
    TWIP_REAL k_p_theta, k_d_theta, k_p_v, k_i_v, eta_star, tv, tm;
    int i, iv, iv1, jm, jm1;{mlp["declarations"]}
    if (s->fault) {{ twip_trip_(s, out, s->fault); return; }}
    if (!twip_inputs_finite_(in)) {{ twip_trip_(s, out, 1); return; }}
    if (TWIP_FABS(in->pitch) > TWIP_FALL_ANGLE) {{ twip_trip_(s, out, 2); return; }}
    if (!s->started) {{
        for (i = 0; i < 2; ++i) {{
            s->enc[i] = in->wheel_angle[i] - (TWIP_ANGLE)(TWIP_DT * (s->init_rate[i] - in->pitch_rate));
            s->rate[i] = s->init_rate[i];
            s->wheel_acc[i] = TWIP_C(0.0);
        }}
        s->pitch = in->pitch - TWIP_DT * in->pitch_rate;
        s->pitch_rate = in->pitch_rate;
        s->pitch_acc = s->chassis_acc = s->vel_int = s->yaw_int = TWIP_C(0.0);
        s->indicator = s->gate = s->friction = TWIP_C(0.0);
        s->started = 1;
    }}
    for (i = 0; i < 2; ++i) {{
        d_enc[i] = (TWIP_REAL)twip_unwrap_(in->wheel_angle[i] - s->enc[i]);
        if (TWIP_WHEEL_RATE_FROM_GYRO > TWIP_C(0.0)) rate[i] = d_enc[i] / TWIP_DT + in->pitch_rate;
        else rate[i] = (d_enc[i] + (in->pitch - s->pitch)) / TWIP_DT;
        if (!isfinite(rate[i])) {{ twip_trip_(s, out, 1); return; }}
        if (TWIP_FABS(rate[i]) * TWIP_DT > TWIP_MAX_STEP) {{ twip_trip_(s, out, 3); return; }}
    }}
    for (i = 0; i < 2; ++i) {{
        wacc[i] = s->wheel_acc[i] + TWIP_BETA * ((rate[i] - s->rate[i]) / TWIP_DT - s->wheel_acc[i]);
    }}
    pacc_raw = (in->pitch_rate - s->pitch_rate) / TWIP_DT;
    pacc = s->pitch_acc + TWIP_BETA * (pacc_raw - s->pitch_acc);
    sn = TWIP_SIN(in->pitch);
    co = TWIP_COS(in->pitch);
    vdot_raw = in->imu_ax * co + in->imu_az * sn
               - TWIP_L_IMU * (pacc_raw * co - in->pitch_rate * in->pitch_rate * sn);
    cacc = s->chassis_acc + TWIP_BETA * (vdot_raw - s->chassis_acc);
    norm = TWIP_R * TWIP_WHEEL_ACC_MAX;
    for (i = 0; i < 2; ++i) eta[i] = TWIP_FABS(cacc - TWIP_R * wacc[i]) / norm;   /* eq. (6) */

    force = ((in->torque[0] + in->torque[1])
             - TWIP_C(2.0) * TWIP_J_WHEEL * ((wacc[0] + wacc[1]) / TWIP_C(2.0))) / TWIP_R;
    pendulum = TWIP_M_BODY * TWIP_L * (in->pitch_rate * in->pitch_rate * sn - pacc * co);
    tau_max = (TWIP_MTT_K + TWIP_R) * force + TWIP_MTT_K * pendulum;           /* eq. (12) */
    normal = TWIP_WEIGHT - TWIP_M_BODY * TWIP_L * (sn * pacc + co * (in->pitch_rate * in->pitch_rate));
    if (normal < TWIP_C(0.1) * TWIP_WEIGHT) normal = TWIP_C(0.1) * TWIP_WEIGHT;
    friction = s->friction + TWIP_BETA_FRICTION * (TWIP_FABS(force) / normal - s->friction);

    v_wheel = TWIP_R * ((rate[0] + rate[1]) / TWIP_C(2.0));
    /* the gain schedule at (V, mu): bilinear, clamped to the knots */
    twip_cell_(TWIP_SPEED_KNOTS, TWIP_N_SPEED, v_wheel, &iv, &iv1, &tv);
    twip_cell_(TWIP_FRICTION_KNOTS, TWIP_N_FRICTION, friction, &jm, &jm1, &tm);
    k_p_theta = twip_bilinear_(0, iv, iv1, jm, jm1, tv, tm);
    k_d_theta = twip_bilinear_(1, iv, iv1, jm, jm1, tv, tm);
    k_p_v = twip_bilinear_(2, iv, iv1, jm, jm1, tv, tm);
    k_i_v = twip_bilinear_(3, iv, iv1, jm, jm1, tv, tm);
    eta_star = twip_bilinear_(4, iv, iv1, jm, jm1, tv, tm);
    e_v = in->v_ref - v_wheel;
    vel_int = s->vel_int + TWIP_DT * e_v;
    u_pitch = k_p_theta * (TWIP_C(0.0) - in->pitch) + k_d_theta * (TWIP_C(0.0) - in->pitch_rate);
    u_vel_cmd = k_p_v * e_v + k_i_v * vel_int;
    e_yaw = in->yaw_rate_ref - in->yaw_rate;
    yaw_int = s->yaw_int + TWIP_DT * e_yaw;
    u_yaw = TWIP_K_P_YAW * e_yaw + TWIP_K_I_YAW * yaw_int;

    /* the switch: filtered indicator, adaptive threshold, hysteresis, blend */
    indicator = eta[0] > eta[1] ? eta[0] : eta[1];
    if (TWIP_INDICATOR_FILTERED > TWIP_C(0.0))
        indicator = s->indicator + TWIP_BETA_INDICATOR * (indicator - s->indicator);
    demand = TWIP_FABS(u_vel_cmd) / TWIP_DEMAND_NORM;
    threshold = eta_star + TWIP_FRICTION_GAIN * friction + TWIP_DEMAND_GAIN * demand;
#if TWIP_MODE == TWIP_MODE_PID
    gate = TWIP_C(0.0);
#elif TWIP_MODE == TWIP_MODE_MTTE
    gate = TWIP_C(1.0);
#else
    {{
    TWIP_REAL x_sw, above, hold, ramp, y;
    x_sw = indicator - threshold;
    above = twip_h_(x_sw);
    hold = twip_h_(threshold - indicator) - twip_h_(TWIP_RELEASE_RATIO * threshold - indicator);
    if (TWIP_BLEND_WIDTH > TWIP_C(0.0)) {{
        y = x_sw / TWIP_BLEND_WIDTH - TWIP_C(0.5);
        ramp = TWIP_C(0.5) + (y - twip_pos_(y - TWIP_C(0.5)) + twip_pos_(-y - TWIP_C(0.5)));
    }} else {{
        ramp = TWIP_C(1.0);
    }}
    gate = above * ramp + hold * s->gate;
    }}
#endif
#if TWIP_MODE == TWIP_MODE_MTTE
    limited_input = u_pitch + u_vel_cmd;
#else
    limited_input = u_vel_cmd;
#endif
    bound = TWIP_FABS(tau_max) + TWIP_SLEW_HEADROOM;
    clipped = limited_input - twip_pos_(limited_input - bound) + twip_pos_(-limited_input - bound);
    limited = gate * clipped + (TWIP_C(1.0) - gate) * limited_input;
#if TWIP_MODE == TWIP_MODE_MTTE
    tau = limited;
#else
    tau = u_pitch + limited;
#endif{mlp["step"]}
    {{
    const TWIP_REAL checked[{n_checked}] = {{rate[0], rate[1], wacc[0], wacc[1], pacc, cacc, eta[0], eta[1],
                                    vel_int, yaw_int, u_pitch, u_vel_cmd, u_yaw, force, pendulum,
                                    tau_max, indicator, friction, threshold, gate, tau, k_p_theta,
                                    k_d_theta, k_p_v, k_i_v, eta_star{more_checked}}};
    for (i = 0; i < {n_checked}; ++i) {{
        if (!isfinite(checked[i])) {{ twip_trip_(s, out, 4); return; }}   /* overflow */
    }}
    }}
    out->torque[0] = twip_sat_(TWIP_C(0.5) * (tau - u_yaw));
    out->torque[1] = twip_sat_(TWIP_C(0.5) * (tau + u_yaw));
    out->u_pitch = u_pitch;
    out->u_vel = {tau_paper} - u_pitch;{mlp["u_vel"]}
    out->tau = tau;
    out->tau_max = tau_max;
    out->eta[0] = eta[0];
    out->eta[1] = eta[1];
    out->limiter = gate;
    out->threshold = threshold;
    out->indicator = indicator;
    out->friction_estimate = friction;
    out->fault = 0;
    for (i = 0; i < 2; ++i) {{
        s->enc[i] = in->wheel_angle[i];
        s->rate[i] = rate[i];
        s->wheel_acc[i] = wacc[i];
    }}
    s->pitch = in->pitch;
    s->pitch_rate = in->pitch_rate;
    s->pitch_acc = pacc;
    s->chassis_acc = cacc;
    s->vel_int = vel_int;
    s->yaw_int = yaw_int;
    s->indicator = indicator;
    s->gate = gate;
    s->friction = friction;
}}

#endif /* TWIP_CONTROLLER_H */
"""
