"""Closed-loop simulation: plant, sensors and controller at one control period per step.

A plant is chosen by name (``"longitudinal"`` or ``"full"``); both share one interface
(``step_with_contact(state, wheel_torques, robot, surface, smoothing, dt=...)`` and
``kinematics(prev, new, wheel_torques, normal_force, robot, dt)``), so a scenario, a study or a
tuning run picks a backend by name and nothing else changes.

Each period ``k`` (``dt = controller.dt``, default 1 ms):

1. the sensors read the plant after step ``k−1`` (:func:`twipjax.dynamics.sensors.measure`, noise
   from ``fold_in(key, k)``, so results do not depend on batch or chunk sizes), with each sensor's
   optional one-sample delay;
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

from twipjax.control.controller import (
    ControllerInfo,
    ControllerParams,
    Reference,
    controller_step,
    init_state,
)
from twipjax.control.defaults import FALL_ANGLE_DEG
from twipjax.dynamics import full, longitudinal
from twipjax.dynamics.friction import EXACT_CONTACT, ContactSmoothing
from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.sensors import (
    IDEAL_SENSORS,
    Measurement,
    SensorConfig,
    delay,
    ideal_measurement,
    measure,
)
from twipjax.dynamics.surface import Surface

FALL_ANGLE = math.radians(FALL_ANGLE_DEG)


class Plant(NamedTuple):
    """A plant model's functions (see the module docstring)."""

    step_with_contact: Callable
    kinematics: Callable


PLANTS = {
    "longitudinal": Plant(longitudinal.step_with_contact, longitudinal.kinematics),
    "full": Plant(full.step_with_contact, full.kinematics),
}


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
    fallen: Any  # (n,) bool
    info: ControllerInfo  # controller signals, each (n, ...)
    measurement: Measurement  # what the controller was given, each (n, ...)


def wheel_slip(kin, robot: RobotParams):
    """(2,) slip velocity of each wheel, m/s: wheel-centre velocity minus r ω."""
    half = 0.5 * robot.track
    centre = kin.v + jnp.array([-half, half]) * kin.yaw_rate
    return centre - robot.r * kin.wheel_rate


def simulate(
    plant_name: str,
    initial_state,
    reference: Reference,
    robot: RobotParams,
    surface: Surface,
    controller: ControllerParams,
    sensors: SensorConfig = IDEAL_SENSORS,
    key=None,
    smoothing: ContactSmoothing = EXACT_CONTACT,
    *,
    substeps: int = 1,
    fall_angle: float = FALL_ANGLE,
) -> Trajectory:
    """Run the closed loop over the reference profile (``reference.v_ref``: (n,) per period)."""
    plant = PLANTS[plant_name]
    dt = controller.dt
    sub_dt = dt / substeps
    if key is None:
        key = jax.random.PRNGKey(0)

    zeros2 = jnp.zeros(2)
    kin0 = plant.kinematics(initial_state, initial_state, zeros2, jnp.ones(()), robot, dt)
    meas0 = ideal_measurement(kin0, robot)
    ctrl0 = init_state(meas0, controller, kin0.wheel_rate)

    def plant_step(state, torques):
        normal = jnp.zeros(())
        mu_k = jnp.zeros(2)
        for _ in range(substeps):
            state, contact = plant.step_with_contact(state, torques, robot, surface, smoothing,
                                                     dt=sub_dt)
            normal = contact.normal_force
            mu_k = contact.mu_k + zeros2
        return state, normal, mu_k

    def body(carry, inputs):
        state, ctrl, meas, meas_prev, fallen = carry
        k, ref = inputs
        delivered = delay(meas, meas_prev, sensors)
        torques, ctrl, info = controller_step(ctrl, delivered, ref, controller)
        torques = jnp.where(fallen, 0.0, torques)
        new, normal, mu_k = plant_step(state, torques)
        new = jax.tree.map(lambda a, b: jnp.where(fallen, a, b), state, new)
        kin = plant.kinematics(state, new, torques, normal, robot, dt)
        meas_new = measure(kin, robot, sensors, jax.random.fold_in(key, k))
        fallen = fallen | (jnp.abs(kin.pitch) > fall_angle)
        out = Trajectory(
            t=(k + 1) * dt, x=kin.x, y=kin.y, yaw=kin.yaw, v=kin.v, pitch=kin.pitch,
            yaw_rate=kin.yaw_rate, wheel_rate=kin.wheel_rate, slip=wheel_slip(kin, robot),
            torque=kin.wheel_torque, normal_force=normal, mu_k=mu_k, v_ref=ref.v_ref,
            yaw_rate_ref=ref.yaw_rate_ref, fallen=fallen, info=info, measurement=delivered,
        )
        return (new, ctrl, meas_new, meas, fallen), out

    n = jnp.shape(reference.v_ref)[0]
    carry0 = (initial_state, ctrl0, meas0, meas0, jnp.zeros((), bool))
    _, traj = jax.lax.scan(body, carry0, (jnp.arange(n), reference))
    return traj
