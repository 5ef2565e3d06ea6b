"""Native MuJoCo (C) plant: the robot stand-in on which the frozen controller is validated.

:class:`NativeTwip` wraps ``mujoco.MjModel``/``MjData`` of :mod:`twipjax.dynamics.mjcf`. It is
host-side and stateful by nature (MuJoCo's C data), the one such object in the package: a
controller runs against it step by step at 1 kHz from MuJoCo's sensors, as on the real robot.

``read()`` returns what the robot's computer would read (SI units, the conventions of
:mod:`twipjax.dynamics.sensors`): encoder angles relative to the body (the hinge angles), pitch
and yaw rate as an attitude filter reports them, the gyro's pitch rate (the body's angular
velocity about its y axis), the accelerometer mapped to the eq. (7) convention, and the motor
torques applied in the last step. Timing, as in :func:`twipjax.dynamics.mjx_plant.kinematics`:
angles and rates are those of the state after the last step; the accelerometer is the one MuJoCo
evaluates during that step (``mj_step`` computes ``sensordata`` at the state it starts from,
with that step's acceleration), mapped with the new pitch. (MuJoCo's ``jointpos`` and ``gyro``
sensors would be one step stale.)

Layout (:mod:`twipjax.dynamics.mjcf`): ``qpos = (x, y, z, quaternion w x y z, hinge_l,
hinge_r)``, ``qvel = (world linear velocity (3), body-frame angular velocity (3), hinge rates)``;
``sensordata = (accelerometer (3), gyro (3), encoders (2))`` in the IMU site's frame (the body's).
"""

from __future__ import annotations

import math

import numpy as np

from twipjax.dynamics.constants import CONTROL_PERIOD, FALL_ANGLE_DEG
from twipjax.dynamics.mjcf import mj_model
from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.surface import Surface


class NativeTwip:
    """A TWIP on a surface in native MuJoCo, advanced by :meth:`step`."""

    def __init__(self, robot: RobotParams, surface: Surface, *, dt: float = CONTROL_PERIOD,
                 friction_blend: float = 0.0, iterations: int = 4, ls_iterations: int = 8):
        import mujoco

        self._mujoco = mujoco
        self.robot = robot
        self.model = mj_model(robot, surface, dt=dt, friction_blend=friction_blend,
                              iterations=iterations, ls_iterations=ls_iterations)
        self.data = mujoco.MjData(self.model)
        self.dt = dt
        self.applied = np.zeros(2)

    def reset(self, v: float = 0.0, pitch: float = 0.0, ground: float = 0.0, sink: float = 0.0):
        """Upright-ish at rest or rolling at ``v`` without slip; ``sink`` lowers the axle (m)."""
        m, d = self.model, self.data
        self._mujoco.mj_resetData(m, d)
        r = self.robot.r
        d.qpos[:3] = (0.0, 0.0, r + ground - sink)
        d.qpos[3:7] = (math.cos(0.5 * pitch), 0.0, math.sin(0.5 * pitch), 0.0)
        d.qvel[0] = v
        d.qvel[6:8] = v / r
        self.applied = np.zeros(2)
        self._mujoco.mj_forward(m, d)

    def attitude(self):
        """``(pitch, yaw)`` in rad from the free joint's quaternion, as
        :func:`twipjax.dynamics.mjx_plant.attitude`: pitch is the lean of the body axis along the
        heading (positive forward), yaw the heading (counter-clockwise seen from above)."""
        q = self.data.qpos[3:7]
        w, x, y, z = q
        y_b = (2 * (x * y - w * z), 1 - 2 * (x * x + z * z))
        z_b = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
        yaw = math.atan2(-y_b[0], y_b[1])
        forward = z_b[0] * math.cos(yaw) + z_b[1] * math.sin(yaw)
        return math.atan2(forward, z_b[2]), yaw

    def read(self) -> dict:
        """The robot computer's inputs after the last step (see the module docstring)."""
        d, g = self.data, self.robot.g
        pitch, _ = self.attitude()
        w = d.qvel[3:6]
        f = d.sensordata
        return {
            "wheel_angle_left": float(d.qpos[7]), "wheel_angle_right": float(d.qpos[8]),
            "pitch": pitch, "pitch_rate": float(w[1]),
            "yaw_rate": -math.sin(pitch) * float(w[0]) + math.cos(pitch) * float(w[2]),
            "imu_ax": float(f[0]) + 2 * g * math.sin(pitch),
            "imu_az": float(f[2]) - 2 * g * math.cos(pitch),
            "torque_left": float(self.applied[0]), "torque_right": float(self.applied[1]),
        }

    def step(self, tau_left: float, tau_right: float):
        """Advance one ``mj_step`` of ``dt`` with these wheel torques (N·m, positive driving
        forward), each clipped to ±``torque_max``; the clipped pair is what :meth:`read` reports
        as applied."""
        lim = self.robot.torque_max
        self.applied = np.clip([tau_left, tau_right], -lim, lim)
        self.data.ctrl[:] = self.applied
        self._mujoco.mj_step(self.model, self.data)

    @property
    def x(self) -> float:
        """m, the axle centre's world x position (the free joint's)."""
        return float(self.data.qpos[0])

    @property
    def forward_speed(self) -> float:
        """m/s, the axle centre's world velocity along the heading (positive forward)."""
        _, yaw = self.attitude()
        return float(self.data.qvel[0] * math.cos(yaw) + self.data.qvel[1] * math.sin(yaw))


def run_frozen(plant: NativeTwip, controller, v_ref, yaw_rate_ref=None, *, v0=0.0,
               fall_deg=FALL_ANGLE_DEG, renderer_callback=None):
    """Run a :class:`~twipjax.control.frozen.FrozenController` on the native plant, one plant step
    per control period (the controller's ``dt`` must be the plant's).

    ``v_ref``: (n,) set-points per period. Returns a dict of (n,) arrays (t, x, v, pitch,
    torque_left/right, eta_max, limiter) and ``fall_time`` (None if it stayed upright).
    """
    if not math.isclose(float(controller.config.dt), plant.dt, rel_tol=1e-12):
        raise ValueError(f"controller period {controller.config.dt} s != plant step {plant.dt} s")
    n = len(v_ref)
    yaw_rate_ref = np.zeros(n) if yaw_rate_ref is None else yaw_rate_ref
    controller.reset(v0 / plant.robot.r, v0 / plant.robot.r)
    log = {k: np.zeros(n) for k in ("t", "x", "v", "pitch", "torque_left", "torque_right",
                                    "eta_max", "limiter")}
    fall_time = None
    for k in range(n):
        s = plant.read()
        tl, tr = controller.step(v_ref[k], yaw_rate_ref[k], s["wheel_angle_left"],
                                 s["wheel_angle_right"], s["pitch"], s["pitch_rate"], s["yaw_rate"],
                                 s["imu_ax"], s["imu_az"], s["torque_left"], s["torque_right"])
        plant.step(tl, tr)
        info = controller.last_info
        pitch, _ = plant.attitude()
        for key, value in (("t", (k + 1) * plant.dt), ("x", plant.x), ("v", plant.forward_speed),
                           ("pitch", pitch), ("torque_left", tl), ("torque_right", tr),
                           ("eta_max", max(info["eta"])), ("limiter", info["limiter"])):
            log[key][k] = value
        if renderer_callback is not None:
            renderer_callback(plant, k)
        if abs(pitch) > math.radians(fall_deg):
            fall_time = (k + 1) * plant.dt
            for key in log:
                log[key] = log[key][: k + 1]
            break
    log["fall_time"] = fall_time
    return log
