"""Plant models of the TWIP and what they share: robot parameters, surfaces, friction, sensors.

Analytic plants: :mod:`~twipjax.dynamics.longitudinal` (planar, eq. (1) with wheel slip) and
:mod:`~twipjax.dynamics.full` (position, yaw, pitch, vertical axle motion, two slipping wheels;
:mod:`~twipjax.dynamics.full_reference` is its test oracle). MuJoCo plants:
:mod:`~twipjax.dynamics.mjcf` (the generated model), :mod:`~twipjax.dynamics.mjx_plant` (MJX,
batched) and :mod:`~twipjax.dynamics.mujoco_native` (native C, host-side). Shared data:
:mod:`~twipjax.dynamics.params` (:class:`~twipjax.dynamics.params.RobotParams`),
:mod:`~twipjax.dynamics.surface`, :mod:`~twipjax.dynamics.friction` and
:mod:`~twipjax.dynamics.sensors`; :mod:`~twipjax.dynamics.linear` is the linear analysis about
upright. SI units and the sign conventions of :mod:`twipjax.dynamics.params` throughout.
"""
