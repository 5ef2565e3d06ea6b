"""MJCF generation: the MuJoCo model of a TWIP on a twipjax surface, built from the parameters.

Host-side (like MJX's ``io.py``): text and ``mujoco.MjModel`` construction, never under ``jit``.
The XML is generated from :class:`RobotParams` and :class:`Surface`; nothing is hand-copied.

Model
-----
* ``pendulum``: a free body whose frame origin is the **axle centre** (x forward, y left, z up;
  a positive rotation about y is a forward lean, as θ). Its inertial frame sits at ``(0, 0, l)``
  with mass m_B and diagonal inertia (I_1, I_2, I_3). Site ``imu`` at ``(0, 0, l_IMU)`` carries an
  accelerometer and a gyro.
* ``wheel_l``/``wheel_r`` at ``y = ±track/2``: hinge joints about y (positive = forward rolling,
  measured relative to the pendulum, as an encoder), mass m_W, inertia (K_W, J_W, K_W). The
  collision geometry is a sphere of radius r (a wheel touches the ground at one point; spheres
  are MJX's most robust collision primitive) and a cylinder is drawn for the eye.
* Two ``motor`` actuators, gear 1, ``ctrlrange = ±torque_max``; ``jointpos`` sensors on the hinges.
* Terrain: the floor plane (floor friction), ``MAX_PATCHES`` ice plates 1 mm thick lying on the
  floor (``priority = 1`` so their friction governs their contacts; an unused plate is parked far
  away), and a platform box for the step (its top at ``step_height`` for X < ``step_x``).

Friction mapping
----------------
MuJoCo has one coefficient per geom (sliding friction = stick threshold). twipjax maps
``μ = μ_k + friction_blend (μ_s − μ_k)`` with ``friction_blend = 0`` by default: MuJoCo's surfaces
carry the **kinetic** coefficient, the conservative choice, since once a wheel slips the kinetic
traction decides whether the robot recovers. ``friction_blend = 1`` gives the static value.
"""

from __future__ import annotations

import numpy as np

from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.surface import MAX_PATCHES, Surface

PLATE = 0.001  # m, thickness of an ice plate
PARK = 1000.0  # m, X where unused plates and platforms wait
WHEEL_WIDTH = 0.06


def mapped_friction(mu_s, mu_k, friction_blend=0.0):
    """The single MuJoCo coefficient for a surface with ``mu_s`` and ``mu_k``."""
    return mu_k + friction_blend * (mu_s - mu_k)


def terrain_geoms(surface: Surface, friction_blend: float = 0.0):
    """Per terrain geom: (pos (3,), size (3,), friction) arrays, in the order of :func:`mjcf_xml`.

    Order: ``MAX_PATCHES`` plates, then the platform. Pure ``jax.numpy``: the MJX backend calls
    it under ``jit`` to vary the layout per environment.
    """
    import jax.numpy as xp

    x0, x1 = surface.patch_x_start, surface.patch_x_end
    y0 = xp.maximum(surface.patch_y_min, -50.0)
    y1 = xp.minimum(surface.patch_y_max, 50.0)
    used = x1 < PARK / 2
    cx = xp.where(used, 0.5 * (x0 + x1), PARK)
    hx = xp.where(used, 0.5 * (x1 - x0), 1.0)
    cy = xp.where(used, 0.5 * (y0 + y1), 0.0)
    hy = xp.where(used, 0.5 * (y1 - y0), 1.0)
    plate_pos = xp.stack([cx, cy, xp.full_like(cx, 0.5 * PLATE)], axis=-1)
    plate_size = xp.stack([hx, hy, xp.full_like(cx, 0.5 * PLATE)], axis=-1)
    plate_mu = mapped_friction(surface.patch_mu_s, surface.patch_mu_k, friction_blend)
    h = surface.step_height
    has_step = h > 0
    half = 25.0
    platform_pos = xp.stack([xp.where(has_step, surface.step_x - half, PARK), 0.0 * h,
                             xp.where(has_step, 0.5 * h, -1.0)])
    platform_size = xp.stack([half + 0.0 * h, 10.0 + 0.0 * h, xp.where(has_step, 0.5 * h, 0.1)])
    floor_mu = mapped_friction(surface.mu_s, surface.mu_k, friction_blend)
    return plate_pos, plate_size, plate_mu, platform_pos, platform_size, floor_mu


def mjcf_xml(params: RobotParams, surface: Surface, *, dt: float = 1e-3, friction_blend=0.0,
             iterations: int = 4, ls_iterations: int = 8) -> str:
    """The MJCF text for this robot on this surface."""
    p = {k: float(v) for k, v in params._asdict().items()}
    plate_pos, plate_size, plate_mu, pf_pos, pf_size, floor_mu = (
        np.asarray(a) for a in terrain_geoms(surface, friction_blend))
    f = lambda v: " ".join(f"{float(x):.9g}" for x in np.ravel(v))  # noqa: E731
    plates = "\n".join(
        f'    <geom name="ice{i}" type="box" pos="{f(plate_pos[i])}" size="{f(plate_size[i])}" '
        f'friction="{float(plate_mu[i]):.9g} 0 0" priority="1" condim="3" rgba="0.6 0.85 1 1"/>'
        for i in range(MAX_PATCHES))
    half = 0.5 * p["track"]
    wheel = lambda name, y: f"""      <body name="{name}" pos="0 {y:.9g} 0">
        <joint name="{name}" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 0" mass="{p['m_wheel']:.9g}" diaginertia="{p['K_wheel']:.9g} {p['J_wheel']:.9g} {p['K_wheel']:.9g}"/>
        <geom name="{name}_contact" type="sphere" size="{p['r']:.9g}" condim="3" friction="1 0 0" rgba="0 0 0 0"/>
        <geom name="{name}_tyre" type="cylinder" size="{p['r']:.9g} {0.5 * WHEEL_WIDTH:.9g}" euler="90 0 0" contype="0" conaffinity="0" mass="0" rgba="0.15 0.15 0.15 1"/>
      </body>"""  # noqa: E731, E501
    return f"""<mujoco model="twip">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt:.9g}" integrator="Euler" cone="pyramidal" iterations="{iterations}" ls_iterations="{ls_iterations}" gravity="0 0 {-p['g']:.9g}">
    <flag eulerdamp="disable"/>
  </option>
  <statistic extent="4" center="2 0 0.3"/>  <!-- parked terrain geoms would inflate the extent (and the camera's near plane) -->
  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.6 0.75 0.9" rgb2="0.95 0.95 1" width="64" height="64"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.78" rgb2="0.72 0.72 0.68" width="64" height="64"/>
    <material name="floor" texture="grid" texrepeat="10 10"/>
  </asset>
  <worldbody>
    <light pos="0 0 5" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="0 0 0.1" friction="{float(floor_mu):.9g} 0 0" condim="3" material="floor"/>
{plates}
    <geom name="platform" type="box" pos="{f(pf_pos)}" size="{f(pf_size)}" friction="{float(floor_mu):.9g} 0 0" condim="3" rgba="0.7 0.7 0.65 1"/>
    <body name="pendulum" pos="0 0 {p['r']:.9g}">
      <freejoint name="root"/>
      <inertial pos="0 0 {p['l']:.9g}" mass="{p['m_body']:.9g}" diaginertia="{p['I_roll']:.9g} {p['I_pitch']:.9g} {p['I_yaw']:.9g}"/>
      <geom name="body_box" type="box" pos="0 0 {p['l']:.9g}" size="0.1 0.18 {p['l']:.9g}" contype="0" conaffinity="0" mass="0" rgba="0.3 0.4 0.7 1"/>
      <site name="imu" pos="0 0 {p['l_imu']:.9g}"/>
{wheel("wheel_l", half)}
{wheel("wheel_r", -half)}
    </body>
  </worldbody>
  <actuator>
    <motor name="motor_l" joint="wheel_l" gear="1" ctrlrange="{-p['torque_max']:.9g} {p['torque_max']:.9g}"/>
    <motor name="motor_r" joint="wheel_r" gear="1" ctrlrange="{-p['torque_max']:.9g} {p['torque_max']:.9g}"/>
  </actuator>
  <sensor>
    <accelerometer name="imu_acc" site="imu"/>
    <gyro name="imu_gyro" site="imu"/>
    <jointpos name="enc_l" joint="wheel_l"/>
    <jointpos name="enc_r" joint="wheel_r"/>
  </sensor>
</mujoco>
"""


def mj_model(params: RobotParams, surface: Surface, **kwargs):
    """A compiled ``mujoco.MjModel`` (see :func:`mjcf_xml` for the keyword options)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(mjcf_xml(params, surface, **kwargs))
