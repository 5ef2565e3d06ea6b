"""Closed-loop simulation: plant, sensors and controller at one control period per step.

A plant is chosen by name (``"longitudinal"`` or ``"full"``); both share one interface
(``step_with_contact(state, wheel_torques, robot, surface, smoothing, dt=...)`` and
``kinematics(prev, new, wheel_torques, normal_force, robot, dt)``), so a scenario, a study or a
tuning run picks a backend by name and nothing else changes.

Each period ``k`` (``dt = controller.dt``, default 1 ms):

1. the sensors read the plant after step ``k−1`` (:func:`twipjax.dynamics.sensors.measure`, noise
   from ``fold_in(key, k)``, so results do not depend on batch or chunk sizes; the attitude filter
   and the gyro bias walk carry their memory), through each sensor's delay line (0 to
   ``MAX_DELAY`` periods);
2. the controller computes the wheel torques;
3. the plant advances by ``dt`` (in ``substeps`` equal sub-steps with the torque held).

The robot *falls* when ``|θ| > fall_angle`` (50°, the paper's cut-off). From then on the plant is
frozen and the torques are zero, so a fallen run never produces garbage or NaN.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from twipjax.control.controller import ControllerParams, as_controller
from twipjax.control.interface import Controller, Reference
from twipjax.control.interface import initial_state as controller_initial_state
from twipjax.dynamics import full, longitudinal
from twipjax.dynamics.constants import FALL_ANGLE_DEG
from twipjax.dynamics.friction import EXACT_CONTACT, ContactSmoothing
from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.sensors import (
    IDEAL_SENSORS,
    Measurement,
    SensorConfig,
    delay,
    ideal_measurement,
    init_history,
    init_sensor_state,
    measure,
    push_history,
)
from twipjax.dynamics.surface import Surface

FALL_ANGLE = math.radians(FALL_ANGLE_DEG)


def stop_gradient_where(cut, tree):
    """``tree`` with the gradient of its floating-point leaves stopped where ``cut`` (() bool,
    traced) is true; forward values are unchanged and other leaves (flags, counters) pass. The
    closed loop's cut primitive (:func:`simulate_reduce`'s ``gradient_cut``); the gradient
    estimators of :mod:`twipjax.optimize.gradient_estimators` re-export it."""
    def one(a):
        a = jnp.asarray(a)
        if not jnp.issubdtype(a.dtype, jnp.inexact):
            return a
        return jnp.where(cut, jax.lax.stop_gradient(a), a)

    return jax.tree.map(one, tree)


class Plant(NamedTuple):
    """A plant model's functions (see the module docstring)."""

    step_with_contact: Callable
    kinematics: Callable


PLANTS = {
    "longitudinal": Plant(longitudinal.step_with_contact, longitudinal.kinematics),
    "full": Plant(full.step_with_contact, full.kinematics),
}
MJX_PLANTS = ("mjx", "mjx_grad", "mjx_static")
"""MuJoCo MJX backends (imported on first use): forward settings; reverse-mode settings
(``iterations = 1``); and forward settings with MuJoCo's friction set to μ_s instead of μ_k."""


def get_plant(name: str) -> Plant:
    """The plant registered under ``name``; raises ``ValueError`` for an unknown name."""
    if name in PLANTS:
        return PLANTS[name]
    if name in MJX_PLANTS:
        from twipjax.dynamics import mjx_plant

        options = mjx_plant.PLANT_OPTIONS[name]
        return Plant(mjx_plant.options_step(options), mjx_plant.kinematics)
    raise ValueError(f"unknown plant {name!r}; expected one of {sorted(PLANTS) + list(MJX_PLANTS)}")


class Trajectory(NamedTuple):
    """Logged signals, each with a leading time axis (n,); SI units."""

    t: Any  # (n,) s, end of each period
    x: Any  # (n,) m
    y: Any  # (n,) m
    yaw: Any  # (n,) rad
    v: Any  # (n,) m/s, chassis velocity V
    pitch: Any  # (n,) rad
    yaw_rate: Any  # (n,) rad/s
    wheel_rate: Any  # (n, 2) rad/s
    slip: Any  # (n, 2) m/s, wheel-centre velocity minus r ω (negative: the wheel spins ahead)
    torque: Any  # (n, 2) N·m, applied
    normal_force: Any  # (n,) N
    mu_k: Any  # (n, 2) kinetic coefficient under each wheel
    v_ref: Any  # (n,) m/s
    yaw_rate_ref: Any  # (n,) rad/s
    fallen: Any  # (n,) bool, stopped: fallen past the fall angle or diverged (from then on)
    info: Any  # the controller's info pytree (ControllerInfo for the paper's law), each (n, ...)
    measurement: Measurement  # what the controller was given, each (n, ...)
    diverged: Any = None  # (n,) bool, the state became non-finite in this period (and was held)
    command: Any = None  # (n, 2) N·m, the controller's wheel-torque commands (before any clip)
    pitch_rate: Any = None  # (n,) rad/s, θ̇


def wheel_slip(kin, robot: RobotParams):
    """(2,) slip velocity of each wheel, m/s: wheel-centre velocity minus r ω."""
    half = 0.5 * robot.track
    centre = kin.v + jnp.array([-half, half]) * kin.yaw_rate
    return centre - robot.r * kin.wheel_rate


TASK_WINDOW_S = 1.0
"""s: the task's settling window, the last second of a run (the paper's scenarios step their
reference at 3 s of 8, the Monte-Carlo's by 4 s: at least 3 s before it opens)."""
TASK_DISTANCE_FRACTION = 0.5
"""The task's progress bound: the distance travelled (∫V dt, along the heading) must reach this
fraction of the reference's (∫V_ref dt), in its direction, wherever the reference travels at
least :data:`TASK_MIN_REF_DISTANCE`. A law that stands still scores 0 against any reference
that moves; the laws that track reach 0.82–1.4 of it in the paper's scenarios (the lag of a
start from rest on the low side, a stop on ice on the high side), so half is far from both."""
TASK_MIN_REF_DISTANCE = 1.0
"""m: a reference that travels less than this asks only to balance and track its speed: the
progress bound does not apply (otherwise the drift of a robot balancing in place, a millimetre
back or forth, would decide the task against a reference of zero distance)."""
TASK_SPEED_FRACTION = 0.25
"""The task's tracking bound: |mean of V − V_ref over the last :data:`TASK_WINDOW_S`| must be at
most this fraction of the set-point's speed there, |V_ref|, or of :data:`TASK_SPEED_FLOOR` where
that is larger: within a quarter of the commanded speed, and within 0.25 m/s (a quarter of the
paper's 1 m/s reference steps) of a stop or a walking-pace set-point. It is what fails a robot
that never stops on a stop, or that crawls. The paper's gains settle slowly (a PI velocity loop):
with ideal sensors the laws that track are 0.12–0.14 m/s above a 2 m/s set-point 5 s after its
step, and 0.23 m/s at the median of the paper's ice under the Monte-Carlo's model and sensor
uncertainty, so an absolute 0.25 m/s at 2 m/s would fail 40 % of the upright runs of the paper's
law there, which drive."""
TASK_SPEED_FLOOR = 1.0
"""m/s: the set-point speed below which the tracking bound stays at
``TASK_SPEED_FRACTION × TASK_SPEED_FLOOR`` = 0.25 m/s."""


def task_definition() -> dict:
    """The task outcome's constants, for a result file's configuration (JSON)."""
    return {"window_s": TASK_WINDOW_S, "distance_fraction": TASK_DISTANCE_FRACTION,
            "min_ref_distance_m": TASK_MIN_REF_DISTANCE, "speed_fraction": TASK_SPEED_FRACTION,
            "speed_floor_mps": TASK_SPEED_FLOOR}


class Summary(NamedTuple):
    """Per-run outcome: :func:`summary_update` over the periods of a run (bounded memory).

    The *task outcome* ``task_done`` is the run done upright: it did not fall or diverge, it
    travelled at least :data:`TASK_DISTANCE_FRACTION` of the reference's distance (signed, along
    the heading), and its mean speed error over the last :data:`TASK_WINDOW_S` is within
    :data:`TASK_SPEED_FRACTION` of the set-point's speed there (at least 1 m/s:
    :data:`TASK_SPEED_FLOOR`) (:func:`task_done`)."""

    fell: Any  # () bool, |θ| exceeded the fall angle
    diverged: Any  # () bool, the state became non-finite (counted as a failure)
    fall_time: Any  # () s, time of the fall or divergence (the duration if neither)
    max_abs_pitch: Any  # () rad, up to the fall
    max_slip: Any  # () m/s, max over both wheels of |slip|, up to the fall
    tracking_rms: Any  # () m/s, RMS of V − V_ref over the periods before the fall
    final_x: Any  # () m
    distance: Any  # () m, ∫ V dt over the periods before the fall (along the heading)
    ref_distance: Any  # () m, ∫ V_ref dt over the whole run
    final_speed_error: Any  # () m/s, mean V − V_ref over the last TASK_WINDOW_S (see summary_result)
    final_ref_speed: Any  # () m/s, mean V_ref over the same periods
    task_done: Any  # () bool, the task outcome (class docstring)


class SummaryAcc(NamedTuple):
    """Running state of the summary reduction (:func:`summary_init`, :func:`summary_update`)."""

    max_pitch: Any  # () rad
    max_slip: Any  # () m/s
    sq_err: Any  # () m²/s², Σ (V − V_ref)² over the periods alive
    alive: Any  # () periods alive; the period of the fall counts (its motion happened)
    diverged: Any  # () bool
    fall_time: Any  # () s
    final_x: Any  # () m
    stopped: Any  # () bool
    sum_v: Any  # () m/s, Σ V over the periods alive
    sum_v_ref: Any  # () m/s, Σ V_ref over every period
    periods: Any  # () every period
    window_start: Any  # () s, the settling window holds the periods ending after this time
    window_err: Any  # () m/s, Σ (V − V_ref) over the periods alive in the window
    window_ref: Any  # () m/s, Σ V_ref over the periods alive in the window
    window_periods: Any  # () periods alive in the window
    last_err: Any  # () m/s, V − V_ref of the last period alive
    last_ref: Any  # () m/s, V_ref of the last period alive
    last_t: Any  # () s, the end of the last period folded in (0 before the first)


def summary_init(duration) -> SummaryAcc:
    """The summary reduction's state before the first period of a run of ``duration`` s: every
    maximum, sum and count 0, not diverged, not stopped (float and bool () arrays of the
    precision in force); the settling window is the last :data:`TASK_WINDOW_S` of it."""
    zero, no = jnp.zeros(()), jnp.zeros((), bool)
    window_start = jnp.asarray(duration, zero.dtype) - TASK_WINDOW_S
    return SummaryAcc(zero, zero, zero, zero, no, zero, zero, no, zero, zero, zero, window_start,
                      zero, zero, zero, zero, zero, zero)


def summary_update(acc: SummaryAcc, row: Trajectory, was_stopped, diverged_now) -> SummaryAcc:
    """Fold one period's row in. ``was_stopped``: () bool, the run had stopped before this period
    (nothing is counted then); ``diverged_now``: () bool, the state became non-finite in it."""
    alive = ~was_stopped
    err = row.v - row.v_ref
    # half this period as the margin, so that the rounding of t = (k + 1) dt never moves the
    # period that ends at the window's edge across it, at any control period
    in_window = alive & (row.t > acc.window_start + 0.5 * (row.t - acc.last_t))
    return SummaryAcc(
        max_pitch=jnp.where(alive, jnp.maximum(acc.max_pitch, jnp.abs(row.pitch)), acc.max_pitch),
        max_slip=jnp.where(alive, jnp.maximum(acc.max_slip, jnp.max(jnp.abs(row.slip))),
                           acc.max_slip),
        sq_err=acc.sq_err + jnp.where(alive, err**2, 0.0),
        alive=acc.alive + alive,
        diverged=acc.diverged | diverged_now,
        fall_time=jnp.where(row.fallen & alive, row.t, acc.fall_time),
        final_x=row.x,
        stopped=row.fallen,
        sum_v=acc.sum_v + jnp.where(alive, row.v, 0.0),
        sum_v_ref=acc.sum_v_ref + row.v_ref,
        periods=acc.periods + 1,
        window_start=acc.window_start,
        window_err=acc.window_err + jnp.where(in_window, err, 0.0),
        window_ref=acc.window_ref + jnp.where(in_window, row.v_ref, 0.0),
        window_periods=acc.window_periods + in_window,
        last_err=jnp.where(alive, err, acc.last_err),
        last_ref=jnp.where(alive, row.v_ref, acc.last_ref),
        last_t=jnp.asarray(row.t, acc.last_t.dtype),
    )


def speed_tolerance(final_ref_speed):
    """m/s: the task's tracking bound at a final set-point speed (:data:`TASK_SPEED_FRACTION`
    of max(|V_ref|, :data:`TASK_SPEED_FLOOR`)). Elementwise, traceable."""
    return TASK_SPEED_FRACTION * jnp.maximum(jnp.abs(final_ref_speed), TASK_SPEED_FLOOR)


def task_done(fell, diverged, distance, ref_distance, final_speed_error, final_ref_speed):
    """The task outcome (:class:`Summary`): upright, at least :data:`TASK_DISTANCE_FRACTION` of
    the reference's distance in its direction (where it travels at least
    :data:`TASK_MIN_REF_DISTANCE`) and the final speed error within :func:`speed_tolerance` of the
    final set-point. Elementwise, traceable."""
    asks = jnp.abs(ref_distance) >= TASK_MIN_REF_DISTANCE
    progress = jnp.where(ref_distance >= 0, distance >= TASK_DISTANCE_FRACTION * ref_distance,
                         distance <= TASK_DISTANCE_FRACTION * ref_distance) | ~asks
    tracking = jnp.abs(final_speed_error) <= speed_tolerance(final_ref_speed)
    return ~fell & ~diverged & progress & tracking


def summary_result(acc: SummaryAcc, duration) -> Summary:
    """The :class:`Summary` of a run of ``duration`` seconds from its final accumulator.

    ``final_speed_error`` and ``final_ref_speed`` are the means of V − V_ref and V_ref over the
    periods alive in the settling window; a run that stopped before the window opened has none
    there and reports its last period's instead (it failed the task anyway)."""
    dt = duration / jnp.maximum(acc.periods, 1.0)
    fell = acc.stopped & ~acc.diverged
    distance = acc.sum_v * dt
    ref_distance = acc.sum_v_ref * dt
    in_window = acc.window_periods > 0
    final_speed_error = jnp.where(in_window, acc.window_err / jnp.maximum(acc.window_periods, 1.0),
                                  acc.last_err)
    final_ref_speed = jnp.where(in_window, acc.window_ref / jnp.maximum(acc.window_periods, 1.0),
                                acc.last_ref)
    return Summary(
        fell=fell,
        diverged=acc.diverged,
        fall_time=jnp.where(acc.stopped, acc.fall_time, duration),
        max_abs_pitch=acc.max_pitch,
        max_slip=acc.max_slip,
        tracking_rms=jnp.sqrt(acc.sq_err / jnp.maximum(acc.alive, 1.0)),
        final_x=acc.final_x,
        distance=distance,
        ref_distance=ref_distance,
        final_speed_error=final_speed_error,
        final_ref_speed=final_ref_speed,
        task_done=task_done(fell, acc.diverged, distance, ref_distance, final_speed_error,
                            final_ref_speed),
    )


def summarize(traj: Trajectory) -> Summary:
    """The :class:`Summary` of a logged trajectory (the reduction of :func:`simulate_summary`)."""
    n = jnp.shape(traj.t)[0]
    rows = traj._replace(info=None, measurement=None)
    was_stopped = jnp.concatenate([jnp.zeros(1, bool), jnp.asarray(traj.fallen[:-1], bool)])
    diverged = jnp.zeros(n, bool) if traj.diverged is None else traj.diverged

    def body(acc, inputs):
        row, stopped_before, bad = inputs
        return summary_update(acc, row, stopped_before, bad), None

    acc, _ = jax.lax.scan(body, summary_init(traj.t[-1]), (rows, was_stopped, diverged))
    return summary_result(acc, traj.t[-1])


def _closed_loop(plant_name, initial_state, robot, surface, controller, sensors, key, smoothing,
                 substeps, fall_angle, temperature=None):
    """``(carry0, step, observe, advance, wheel_rate0)`` of the closed loop.

    ``step(carry, (k, ref)) -> (carry, (Trajectory row, diverged))`` is one period with the JAX
    controller; it is ``observe(carry) -> measurement``, the controller, then
    ``advance(carry, torques, k) -> (carry, (kinematics, normal, mu_k, finite))``, which
    :func:`external_loop` exposes for a controller outside JAX. ``wheel_rate0``: the wheels'
    initial rates (rad/s)."""
    plant = get_plant(plant_name)
    law, temperature = as_controller(controller, temperature)
    params = law.params
    dt = law.control_period(params)
    sub_dt = dt / substeps
    if key is None:
        key = jax.random.PRNGKey(0)

    noiseless = sensors is IDEAL_SENSORS
    zeros2 = jnp.zeros(2)
    kin0 = plant.kinematics(initial_state, initial_state, zeros2, jnp.ones(()), robot, dt)
    meas0 = ideal_measurement(kin0, robot)
    ctrl0 = controller_initial_state(law, meas0, params, kin0.wheel_rate)
    # Perfect sensors need neither a delay line nor sensor memory (a static choice).
    sensors0 = None if noiseless else init_sensor_state(kin0, sensors)
    history0 = meas0 if noiseless else init_history(meas0)

    def plant_step(state, torques):
        normal = jnp.zeros(())
        mu_k = jnp.zeros(2)
        for _ in range(substeps):
            state, contact = plant.step_with_contact(state, torques, robot, surface, smoothing,
                                                     dt=sub_dt)
            normal = contact.normal_force
            mu_k = contact.mu_k + zeros2
        return state, normal, mu_k

    def observe(carry):
        """The measurement the controller reads this period."""
        history = carry[3]
        return history if noiseless else delay(history, sensors)

    def advance(carry, torques, k):
        """Apply ``torques`` (stopped: 0) for one period, measure, and update the fall flag."""
        state, ctrl, sensor_state, history, stopped = carry
        torques = jnp.where(stopped, 0.0, torques)
        new, normal, mu_k = plant_step(state, torques)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(new)]))
        hold = stopped | ~finite
        new = jax.tree.map(lambda a, b: jnp.where(hold, a, b), state, new)
        kin = plant.kinematics(state, new, torques, normal, robot, dt)
        if noiseless:  # a static choice: perfect sensors draw no random numbers
            history = ideal_measurement(kin, robot)
        else:
            meas_new, sensor_state = measure(kin, robot, sensors, jax.random.fold_in(key, k),
                                             sensor_state, dt)
            history = push_history(history, meas_new)
        stopped = stopped | ~finite | (jnp.abs(kin.pitch) > fall_angle)
        return (new, ctrl, sensor_state, history, stopped), (kin, normal, mu_k, finite)

    def step(carry, inputs):
        k, ref = inputs
        delivered = observe(carry)
        ctrl, torques, info = law.step(carry[1], delivered, ref, params, temperature)
        carry = (carry[0], ctrl, *carry[2:])
        carry, (kin, normal, mu_k, finite) = advance(carry, torques, k)
        stopped = carry[4]
        row = Trajectory(
            t=(k + 1) * dt, x=kin.x, y=kin.y, yaw=kin.yaw, v=kin.v, pitch=kin.pitch,
            yaw_rate=kin.yaw_rate, wheel_rate=kin.wheel_rate, slip=wheel_slip(kin, robot),
            torque=kin.wheel_torque, normal_force=normal, mu_k=mu_k, v_ref=ref.v_ref,
            yaw_rate_ref=ref.yaw_rate_ref, fallen=stopped, info=info, measurement=delivered,
            diverged=~finite, command=torques, pitch_rate=kin.pitch_rate,
        )
        return carry, (row, ~finite)

    carry0 = (initial_state, ctrl0, sensors0, history0, jnp.zeros((), bool))
    return carry0, step, observe, advance, kin0.wheel_rate


def simulate(
    plant_name: str,
    initial_state,
    reference: Reference,
    robot: RobotParams,
    surface: Surface,
    controller: Controller | ControllerParams,
    sensors: SensorConfig = IDEAL_SENSORS,
    key=None,
    smoothing: ContactSmoothing = EXACT_CONTACT,
    *,
    substeps: int = 1,
    fall_angle: float = FALL_ANGLE,
    temperature=None,
) -> Trajectory:
    """Run the closed loop over the reference profile (``reference.v_ref``: (n,) per period).

    ``controller``: any :class:`~twipjax.control.interface.Controller`, run at ``temperature``
    (default 0, exact), or a bare :class:`~twipjax.control.controller.ControllerParams`, the
    paper's law at its own temperature (:func:`~twipjax.control.controller.as_controller`)."""
    carry0, step, *_ = _closed_loop(plant_name, initial_state, robot, surface, controller, sensors,
                                    key, smoothing, substeps, fall_angle, temperature)
    n = jnp.shape(reference.v_ref)[0]

    def body(carry, inputs):
        carry, (row, _) = step(carry, inputs)
        return carry, row

    _, traj = jax.lax.scan(body, carry0, (jnp.arange(n), reference))
    return traj


class ExternalLoop(NamedTuple):
    """The closed loop with the controller outside JAX (e.g. a compiled C runtime), one period
    at a time: ``observe(carry) -> Measurement`` is what the controller reads, and
    ``advance(carry, torques, k) -> (carry, PlantKinematics, fallen)`` applies its (2,) wheel
    torques (N·m) in period ``k`` (the sensor noise of period k is ``fold_in(key, k)``, as in
    :func:`simulate`). ``wheel_rate0``: the wheels' initial rates (rad/s), for the controller's
    reset. Pure functions of one example; the caller applies ``jit`` and ``vmap``."""

    carry0: Any
    observe: Callable
    advance: Callable
    wheel_rate0: Any


def external_loop(
    plant_name: str,
    initial_state,
    robot: RobotParams,
    surface: Surface,
    controller: Controller | ControllerParams,
    sensors: SensorConfig = IDEAL_SENSORS,
    key=None,
    smoothing: ContactSmoothing = EXACT_CONTACT,
    *,
    substeps: int = 1,
    fall_angle: float = FALL_ANGLE,
) -> ExternalLoop:
    """The plant and sensors of :func:`simulate` for a controller that is not a JAX function.

    ``controller`` (a :class:`~twipjax.control.interface.Controller` or ``ControllerParams``) sets
    only the control period ``dt`` and the JAX controller state carried (and unused) in
    ``carry``. Driving ``advance`` with the JAX controller's torques gives
    :func:`simulate`'s trajectory (tested)."""
    carry0, _, observe, advance, rate0 = _closed_loop(plant_name, initial_state, robot, surface,
                                                      controller, sensors, key, smoothing,
                                                      substeps, fall_angle)

    def external_advance(carry, torques, k):
        carry, (kin, _, _, _) = advance(carry, torques, k)
        return carry, kin, carry[4]

    return ExternalLoop(carry0, observe, external_advance, rate0)


def simulate_reduce(
    plant_name: str,
    initial_state,
    reference: Callable,
    steps: int,
    robot: RobotParams,
    surface: Surface,
    controller: Controller | ControllerParams,
    reduce: Callable,
    acc0,
    sensors: SensorConfig = IDEAL_SENSORS,
    key=None,
    smoothing: ContactSmoothing = EXACT_CONTACT,
    *,
    substeps: int = 1,
    fall_angle: float = FALL_ANGLE,
    unroll: int = 1,
    remat: bool = False,
    temperature=None,
    gradient_cut: Callable | None = None,
):
    """The closed loop for ``steps`` periods, folded into an accumulator (no trajectory kept).

    ``reference(t) -> Reference`` gives the set-points at time ``t`` (s);
    ``reduce(acc, row, k, was_stopped, diverged_now) -> acc`` folds each period's
    :class:`Trajectory` row in. Memory does not grow with the horizon. ``unroll`` (static) fuses
    that many periods per loop iteration, which keeps a large batch's state on chip between
    periods on a GPU. ``remat`` (static) wraps each period in ``jax.checkpoint``: reverse mode
    then stores only the carry per period (and, on the full plant with smooth contacts, the
    contact solve's :data:`~twipjax.dynamics.full.REMAT_SAVED`, 20 floats) and recomputes the
    rest, trading flops for memory traffic. ``controller`` and ``temperature``: as in
    :func:`simulate`.

    ``gradient_cut(acc) -> bool`` (static callable, optional): evaluated at the start of every
    period on the accumulator so far; where it is true, reverse mode is cut there: the closed
    loop's whole carry (plant, controller, sensor and delay-line state) enters the period through
    ``stop_gradient``, so no cotangent flows back past it, while the forward values are unchanged
    (:func:`stop_gradient_where`). The reduction decides
    where (a window boundary, a contact switch) and adds what it wants at the cut (a terminal
    value): :func:`twipjax.optimize.tuning.example_loss` does both.
    """
    carry0, step, *_ = _closed_loop(plant_name, initial_state, robot, surface, controller, sensors,
                                    key, smoothing, substeps, fall_angle, temperature)
    dt = as_controller(controller)[0].control_period()

    def body(state, k):
        carry, acc = state
        if gradient_cut is not None:
            carry = stop_gradient_where(gradient_cut(acc), carry)
        was_stopped = carry[4]
        carry, (row, bad) = step(carry, (k, reference(k * dt)))
        return (carry, reduce(acc, row, k, was_stopped, bad)), None

    if remat:  # the full plant's named contact constants are kept, the rest recomputed
        body = jax.checkpoint(body, policy=jax.checkpoint_policies.save_only_these_names(
            *full.REMAT_SAVED))
    (_, acc), _ = jax.lax.scan(body, (carry0, acc0), jnp.arange(steps), unroll=unroll)
    return acc


def simulate_summary(
    plant_name: str,
    initial_state,
    reference: Callable,
    steps: int,
    robot: RobotParams,
    surface: Surface,
    controller: Controller | ControllerParams,
    sensors: SensorConfig = IDEAL_SENSORS,
    key=None,
    smoothing: ContactSmoothing = EXACT_CONTACT,
    *,
    substeps: int = 1,
    fall_angle: float = FALL_ANGLE,
    unroll: int = 1,
    temperature=None,
) -> Summary:
    """The closed loop reduced to a :class:`Summary` (see :func:`simulate_reduce`)."""

    def reduce(acc, row, k, was_stopped, bad):
        return summary_update(acc, row, was_stopped, bad)

    duration = steps * as_controller(controller)[0].control_period()
    acc = simulate_reduce(plant_name, initial_state, reference, steps, robot, surface, controller,
                          reduce, summary_init(duration), sensors, key, smoothing,
                          substeps=substeps, fall_angle=fall_angle, unroll=unroll,
                          temperature=temperature)
    return summary_result(acc, duration)
