"""The MJX contact backend: the TWIP of :mod:`twipjax.dynamics.mjcf` stepped by ``mujoco.mjx``.

It has the analytic plants' interface, so ``sim.simulate("mjx", ...)`` runs the same controller,
scenario or study on MuJoCo's soft-contact physics:

* ``step_with_contact(data, wheel_torques, robot, surface, smoothing, dt=...) -> (data, info)``
* ``kinematics(prev, new, wheel_torques, normal_force, robot, dt) -> PlantKinematics``

The state is an ``mjx.Data``. One compiled base model serves every robot and every surface: each
step writes the robot's masses, inertias, lengths and limits and the surface's plate/platform
layout and friction into the model's arrays (``geom_pos``, ``geom_size``, ``geom_friction``,
``body_mass``, ...), and recomputes the constants MuJoCo's compiler derives from them
(:func:`derived_constants`: subtree masses, ``body_invweight0``, ...), so the robot, friction
and patch layout vary per environment under ``vmap`` with no recompile, and the written model
steps as MuJoCo C does on that robot's own MJCF. ``smoothing`` is ignored (MuJoCo's contacts are
soft already).

Frames against eq. (7): the IMU site's frame is the pendulum frame (x forward along the body,
z along the body axis, y left). MuJoCo's accelerometer reports the specific force (acceleration
minus gravity, +g up at rest); it is mapped to the eq. (7) convention by
``a_x = f_x + 2 g sinθ``, ``a_z = f_z − 2 g cosθ``. The gyro's y component is θ̇. The hinge angles
are relative to the pendulum, as the robot's encoders; absolute wheel angle = hinge + θ. Pitch
and yaw come from the free joint's quaternion (pitch = lean of the body axis along the heading).

Settings (``MjxOptions``; static): ``iterations``/``ls_iterations`` of the Newton solver and the
friction mapping (``friction_blend``, see :mod:`twipjax.dynamics.mjcf`). **Reverse-mode
gradients need ``iterations = 1``**: with more, MJX's solver runs a ``lax.while_loop`` that
``jax.grad`` cannot differentiate; the ``"mjx_grad"`` plant uses ``GRADIENT_OPTIONS``.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from twipjax.dynamics.mjcf import mj_model, terrain_geoms
from twipjax.dynamics.params import RobotParams, paper_robot
from twipjax.dynamics.sensors import PlantKinematics, eq7_from_specific_force
from twipjax.dynamics.surface import MAX_PATCHES, Surface, friction_at, make_surface


class MjxOptions(NamedTuple):
    """Static settings of the MJX plant (hashable: jit's ``static_argnames`` and the model cache).

    ``iterations`` and ``ls_iterations`` are the Newton solver's iteration and line-search
    iteration counts (``iterations = 1`` for reverse-mode gradients, module docstring);
    ``friction_blend`` in [0, 1] maps the surface's coefficients to MuJoCo's single one,
    μ = μ_k + friction_blend (μ_s − μ_k) (0: kinetic, 1: static; :mod:`twipjax.dynamics.mjcf`);
    ``dt`` is the model's timestep in s, which every ``step_with_contact`` call must match.
    """

    iterations: int = 4
    ls_iterations: int = 8
    friction_blend: float = 0.0
    dt: float = 1e-3


DEFAULT_OPTIONS = MjxOptions()
GRADIENT_OPTIONS = MjxOptions(iterations=1, ls_iterations=4)
STATIC_FRICTION_OPTIONS = MjxOptions(friction_blend=1.0)
PLANT_OPTIONS = {"mjx": DEFAULT_OPTIONS, "mjx_grad": GRADIENT_OPTIONS,
                 "mjx_static": STATIC_FRICTION_OPTIONS}

# geom and body indices of the generated model (see mjcf.mjcf_xml)
FLOOR, PLATES, PLATFORM = 0, slice(1, 1 + MAX_PATCHES), 1 + MAX_PATCHES
WHEEL_CONTACTS = (2 + MAX_PATCHES + 1, 2 + MAX_PATCHES + 3)
PENDULUM, WHEEL_L, WHEEL_R = 1, 2, 3


class MjxContactInfo(NamedTuple):
    """What :func:`step_with_contact` reports about the ground contact after one step.

    ``normal_force``: () N, the total normal force on both wheels, estimated from the chassis'
    vertical momentum balance (0 when airborne: every contact more than 1 mm apart);
    ``mu_k``: (2,) the surface's kinetic friction coefficient under the left and the right wheel
    (:func:`twipjax.dynamics.surface.friction_at`; not the ``friction_blend``-mapped one).
    """

    normal_force: Any  # () N, total (estimated from the chassis' vertical momentum)
    mu_k: Any  # (2,) the paper-table kinetic coefficient under each wheel


@functools.lru_cache(maxsize=8)
def base_model(options: MjxOptions = DEFAULT_OPTIONS):
    """``(mujoco.MjModel, mjx.Model)`` compiled once per options (a paper robot on a template)."""

    with jax.ensure_compile_time_eval():  # host-side, even when first called under jit
        return _build(options)


def _build(options):
    from mujoco import mjx

    template = make_surface(step_x=0.0, step_height=0.15)  # platform geom present in the layout
    m = mj_model(paper_robot(), template, dt=options.dt, friction_blend=options.friction_blend,
                 iterations=options.iterations, ls_iterations=options.ls_iterations)
    # a generous bounding radius for the terrain boxes, whose sizes change per environment
    m.geom_rbound[FLOOR + 1:PLATFORM + 1] = 1.0e4
    # derived_constants follows mj_setConst's general branch: no "simple" (rotation-free) bodies,
    # only free and hinge joints
    if np.any(m.body_simple[1:] == 2) or not set(m.jnt_type) <= {0, 3}:
        raise RuntimeError("derived_constants needs a model of free and hinge joints")
    return m, mjx.put_model(m), _resting_penetration(m)


def _resting_penetration(m) -> float:
    """Depth (m) at which MuJoCo's soft contact carries the robot's weight, measured natively.

    :func:`rolling_state` starts the axle this much below ``r`` so that a run does not begin with
    a 1 mm drop onto the floor.
    """
    import mujoco

    d = mujoco.MjData(m)
    d.qpos[2] = m.geom_size[WHEEL_CONTACTS[0], 0]
    d.qpos[0] = 50.0  # on the floor, past the template's platform
    for _ in range(150):  # 0.15 s: the contact settles (time constant 0.02 s), the body barely tips
        mujoco.mj_step(m, d)
    return float(m.geom_size[WHEEL_CONTACTS[0], 0] - d.qpos[2])


@functools.partial(jax.jit, static_argnames="options")
def model_for(robot: RobotParams, surface: Surface, options: MjxOptions = DEFAULT_OPTIONS):
    """The base MJX model with this robot and this surface written into its arrays (and the
    constants derived from the robot recomputed, :func:`derived_constants`).

    Pure and traceable (vmap it over robots or surfaces). Jitted, so that called outside a trace
    it runs as one compiled program: op by op, MJX's kinematics and mass matrix cost ~17 s of
    dispatch on a CPU.
    """
    _, mx, _ = base_model(options)
    plate_pos, plate_size, plate_mu, pf_pos, pf_size, floor_mu = terrain_geoms(
        surface, options.friction_blend)
    geom_pos = mx.geom_pos.at[PLATES].set(plate_pos).at[PLATFORM].set(pf_pos)
    geom_size = mx.geom_size.at[PLATES].set(plate_size).at[PLATFORM].set(pf_size)
    for g in WHEEL_CONTACTS:
        geom_size = geom_size.at[g, 0].set(robot.r)
    friction = mx.geom_friction.at[FLOOR, 0].set(floor_mu).at[PLATES, 0].set(plate_mu)
    friction = friction.at[PLATFORM, 0].set(floor_mu)
    half = 0.5 * robot.track
    body_mass = mx.body_mass.at[PENDULUM].set(robot.m_body).at[WHEEL_L].set(robot.m_wheel)
    body_mass = body_mass.at[WHEEL_R].set(robot.m_wheel)
    wheel_inertia = jnp.stack([robot.K_wheel, robot.J_wheel, robot.K_wheel])
    body_inertia = mx.body_inertia.at[PENDULUM].set(
        jnp.stack([robot.I_roll, robot.I_pitch, robot.I_yaw])).at[WHEEL_L].set(wheel_inertia)
    body_inertia = body_inertia.at[WHEEL_R].set(wheel_inertia)
    body_ipos = mx.body_ipos.at[PENDULUM, 2].set(robot.l)
    body_pos = mx.body_pos.at[WHEEL_L, 1].set(half).at[WHEEL_R, 1].set(-half)
    body_pos = body_pos.at[PENDULUM, 2].set(robot.r)
    geom_rbound = mx.geom_rbound
    for g in WHEEL_CONTACTS:
        geom_rbound = geom_rbound.at[g].set(robot.r)
    qpos0 = mx.qpos0.at[2].set(robot.r)  # the root's compiled position, the body's pos
    site_pos = mx.site_pos.at[0, 2].set(robot.l_imu)
    ctrlrange = jnp.stack([-robot.torque_max, robot.torque_max]) * jnp.ones((2, 1))
    mx = mx.replace(
        geom_pos=geom_pos, geom_size=geom_size, geom_rbound=geom_rbound, geom_friction=friction,
        body_mass=body_mass, body_inertia=body_inertia, body_ipos=body_ipos, body_pos=body_pos,
        site_pos=site_pos, actuator_ctrlrange=ctrlrange, qpos0=qpos0, qpos_spring=qpos0,
    )
    return mx.replace(**derived_constants(mx, base_data(options)))


@functools.lru_cache(maxsize=8)
def base_data(options: MjxOptions = DEFAULT_OPTIONS):
    """An ``mjx.Data`` of the base model (its buffers; :func:`derived_constants` fills them)."""
    from mujoco import mjx

    with jax.ensure_compile_time_eval():
        return mjx.make_data(base_model(options)[1])


def derived_constants(mx, data) -> dict:
    """The model constants MuJoCo's compiler derives from the masses, for the robot in ``mx``.

    ``mj_setConst`` computes them once when an MJCF is compiled, so after :func:`model_for`
    writes new masses, inertias or lengths they would still describe the base robot. Recomputed
    here as ``mj_setConst`` does, at ``qpos0`` from MJX's own mass matrix ``M`` (nv × nv):

    * ``body_subtreemass``: (nbody,) kg, each body's mass plus its descendants';
    * ``dof_M0``: (nv,) the diagonal of ``M``;
    * ``body_invweight0``: (nbody, 2) the mean diagonal of the translational and the rotational
      block of ``J M⁻¹ Jᵀ``, ``J`` the (6, nv) Jacobian at the body's centre of mass (1/kg,
      1/(kg·m²)); zero for the world;
    * ``dof_invweight0``: (nv,) the diagonal of ``M⁻¹``, averaged over the free joint's
      translational and rotational triples;
    * ``actuator_acc0``: (nu,) ``|M⁻¹ moment|``.

    Of these, MJX's step reads only ``body_invweight0`` for this model: it scales every contact
    row's regulariser ``R`` (the softness of the wheel contact). ``dof_invweight0`` (joint limits
    and friction loss), ``body_subtreemass`` (subtree sensors), ``actuator_acc0`` (muscle
    actuators) and ``dof_M0`` (MuJoCo C's damping ratio of position actuators) enter features
    the TWIP does not use. ``data`` is any ``mjx.Data`` of the model (its buffers are
    overwritten).
    """
    from mujoco import mjx

    d = mjx.kinematics(mx, data.replace(qpos=mx.qpos0))
    d = mjx.transmission(mx, mjx.crb(mx, mjx.com_pos(mx, d)))
    mass_matrix = mjx.full_m(mx, d)
    subtree = mx.body_mass
    for i in range(mx.nbody - 1, 0, -1):
        subtree = subtree.at[mx.body_parentid[i]].add(subtree[i])
    # one factorisation of M for every right-hand side: the bodies' (nv, 6) Jacobians at their
    # centres of mass, the unit vectors of the dofs and the actuators' moment arms
    jacs = [jnp.concatenate(mjx.jac(mx, d, d.xipos[i], i), axis=1) for i in range(1, mx.nbody)]
    moment = d._impl.actuator_moment if hasattr(d, "_impl") else d.actuator_moment  # (nu, nv)
    rhs = jnp.concatenate(jacs + [jnp.eye(mx.nv), moment.T], axis=1)
    sol = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(mass_matrix), rhs)
    invweight = [jnp.zeros(2)]
    for b, jac in enumerate(jacs):
        a = jac.T @ sol[:, 6 * b:6 * b + 6]  # J M⁻¹ Jᵀ
        invweight.append(jnp.stack([jnp.trace(a[:3, :3]), jnp.trace(a[3:, 3:])]) / 3.0)
    k = 6 * len(jacs)
    dof_invweight = jnp.diag(sol[:, k:k + mx.nv])
    for j in range(mx.njnt):
        if mx.jnt_type[j] == 0:  # free joint: (tran, tran, tran, rot, rot, rot)
            a = int(mx.jnt_dofadr[j])
            tran, rot = jnp.mean(dof_invweight[a:a + 3]), jnp.mean(dof_invweight[a + 3:a + 6])
            dof_invweight = dof_invweight.at[a:a + 3].set(tran).at[a + 3:a + 6].set(rot)
    return dict(body_subtreemass=subtree, dof_M0=jnp.diag(mass_matrix),
                body_invweight0=jnp.stack(invweight), dof_invweight0=dof_invweight,
                actuator_acc0=jnp.linalg.norm(sol[:, k + mx.nv:], axis=0))


def _quat(pitch, yaw):
    """Quaternion (w, x, y, z) of yaw about z then pitch about the body's y axis."""
    cy, sy = jnp.cos(0.5 * yaw), jnp.sin(0.5 * yaw)
    cp, sp = jnp.cos(0.5 * pitch), jnp.sin(0.5 * pitch)
    return jnp.stack([cy * cp, -sy * sp, cy * sp, sy * cp])


def rolling_state(robot: RobotParams, x=0.0, y=0.0, yaw=0.0, pitch=0.0, v=0.0, pitch_rate=0.0,
                  yaw_rate=0.0, ground=0.0, surface: Surface | None = None,
                  options: MjxOptions = DEFAULT_OPTIONS):
    """An ``mjx.Data`` resting on ground of height ``ground`` and rolling without slip at ``v``.

    Pure and traceable; jitted, so that outside a trace it runs as one compiled program (an
    op-by-op ``mjx.forward`` costs ~35 s of dispatch on a CPU). Every argument but ``options``
    is traced and passed on positionally, so calls that set different keywords share one
    compiled program per ``options`` (a keyword left at its default would otherwise be folded in
    as a constant, a new program for each set of keywords given)."""
    surface = make_surface() if surface is None else surface
    return _rolling_state(robot, x, y, yaw, pitch, v, pitch_rate, yaw_rate, ground, surface,
                          options)


@functools.partial(jax.jit, static_argnames="options")
def _rolling_state(robot, x, y, yaw, pitch, v, pitch_rate, yaw_rate, ground, surface, options):
    from mujoco import mjx

    mx = model_for(robot, surface, options)
    sink = base_model(options)[2]
    half = 0.5 * robot.track
    z = jnp.zeros(())
    qpos = jnp.concatenate([jnp.stack([z + x, z + y, z + robot.r + ground - sink]),
                            _quat(z + pitch, z + yaw),
                            jnp.zeros(2)])
    qvel = jnp.stack([
        z + v * jnp.cos(yaw), z + v * jnp.sin(yaw), z,
        z, z + pitch_rate, z + yaw_rate,  # body-frame angular velocity (exact for yaw = 0 lean)
        (v - half * yaw_rate) / robot.r - pitch_rate, (v + half * yaw_rate) / robot.r - pitch_rate,
    ])
    data = mjx.make_data(mx).replace(qpos=qpos, qvel=qvel)
    return mjx.forward(mx, data)


def attitude(qpos):
    """``(pitch, yaw)`` from the free joint's quaternion."""
    w, qx, qy, qz = qpos[3], qpos[4], qpos[5], qpos[6]
    # body axes in world coordinates (columns of the rotation matrix)
    y_b = jnp.stack([2 * (qx * qy - w * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz + w * qx)])
    z_b = jnp.stack([2 * (qx * qz + w * qy), 2 * (qy * qz - w * qx), 1 - 2 * (qx * qx + qy * qy)])
    yaw = jnp.arctan2(-y_b[0], y_b[1])
    forward = z_b[0] * jnp.cos(yaw) + z_b[1] * jnp.sin(yaw)
    return jnp.arctan2(forward, z_b[2]), yaw


def _world_rates(data):
    """``(v, vz, pitch_rate, yaw_rate)``: forward and vertical axle speed, body rates."""
    pitch, yaw = attitude(data.qpos)
    v = data.qvel[0] * jnp.cos(yaw) + data.qvel[1] * jnp.sin(yaw)
    w_body = data.qvel[3:6]
    yaw_rate = -jnp.sin(pitch) * w_body[0] + jnp.cos(pitch) * w_body[2]
    return pitch, yaw, v, data.qvel[2], w_body[1], yaw_rate


def step_with_contact(data, wheel_torques, robot: RobotParams, surface: Surface, smoothing=None, *,
                      dt: float = 1e-3, options: MjxOptions = DEFAULT_OPTIONS):
    """One ``mjx.step`` of length ``options.dt`` (must equal ``dt``) with the torques applied."""
    from mujoco import mjx

    if isinstance(dt, (int, float)) and abs(dt - options.dt) > 1e-15:
        raise ValueError(f"the MJX model's timestep is {options.dt} s, the caller asked for {dt} s")
    mx = model_for(robot, surface, options)
    tau = jnp.clip(wheel_torques, -robot.torque_max, robot.torque_max)
    new = mjx.step(mx, data.replace(ctrl=tau))
    pitch0, _, _, vz0, pr0, _ = _world_rates(data)
    pitch1, yaw1, _, vz1, pr1, _ = _world_rates(new)
    contact = new._impl.contact if hasattr(new, "_impl") else new.contact
    airborne = jnp.all(contact.dist > 1e-3)
    m_t = robot.m_body + 2.0 * robot.m_wheel
    pitch_acc = (pr1 - pr0) / dt
    normal = (m_t * (robot.g + (vz1 - vz0) / dt)
              - robot.m_body * robot.l * (pitch_acc * jnp.sin(pitch1) + pr1**2 * jnp.cos(pitch1)))
    half = 0.5 * robot.track
    cx, cy = new.qpos[0], new.qpos[1]
    sl, cl = jnp.sin(yaw1), jnp.cos(yaw1)
    mu_l = friction_at(surface, cx - half * sl, cy + half * cl)[1]
    mu_r = friction_at(surface, cx + half * sl, cy - half * cl)[1]
    return new, MjxContactInfo(jnp.where(airborne, 0.0, normal), jnp.stack([mu_l, mu_r]))


def kinematics(prev, new, wheel_torques, normal_force, robot: RobotParams,
               dt: float = 1e-3) -> PlantKinematics:
    """What the sensors see after the step; the IMU reading is MuJoCo's accelerometer."""
    _, _, v0, vz0, pr0, _ = _world_rates(prev)
    pitch, yaw, v, vz, pr, yaw_rate = _world_rates(new)
    hinge, hinge_rate = new.qpos[7:9], new.qvel[6:8]
    specific_force = jnp.stack([new.sensordata[0], new.sensordata[2]])
    return PlantKinematics(
        x=new.qpos[0], y=new.qpos[1], yaw=yaw, v=v, chassis_acc=(v - v0) / dt,
        vertical_acc=(vz - vz0) / dt, pitch=pitch, pitch_rate=pr, pitch_acc=(pr - pr0) / dt,
        yaw_rate=yaw_rate, wheel_angle=hinge + pitch, wheel_rate=hinge_rate + pr,
        wheel_torque=jnp.clip(wheel_torques, -robot.torque_max, robot.torque_max),
        airborne=normal_force <= 0.0,
        imu_acc=eq7_from_specific_force(specific_force, pitch, robot.g),
    )


def options_step(options: MjxOptions):
    """``step_with_contact`` bound to these options (for the plant registry)."""
    return functools.partial(step_with_contact, options=options)

