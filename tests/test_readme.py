"""The README's Python snippets run, in order, in one namespace, and say what they claim."""

import math
import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"
G = 9.81


def python_blocks():
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_python_snippets_run_and_hold(monkeypatch):
    monkeypatch.chdir(README.parent)  # the snippets use repository-relative paths
    blocks = python_blocks()
    assert len(blocks) >= 3, "the README lost its API snippets"
    # The robot-side snippet calls step with the measurements a robot reads: an upright robot at
    # rest, in the documented units.
    ns = {"v_ref": 0.0, "yaw_rate_ref": 0.0, "wheel_angle_left": 0.0, "wheel_angle_right": 0.0,
          "pitch": 0.01, "pitch_rate": 0.0, "yaw_rate": 0.0, "imu_ax": 0.0, "imu_az": -G,
          "torque_left": 0.0, "torque_right": 0.0}
    for i, code in enumerate(blocks):
        exec(compile(code, f"README.md python block {i}", "exec"), ns)
    # What the comments claim.
    assert bool(ns["linear"].is_stabilizing(ns["jnp"].array([-120., -15., -15., -1.2]), ns["robot"]))
    assert float(ns["state"].v) > 1.0  # 3 N·m a wheel forward from 1 m/s: it speeds up
    traj = ns["traj"]
    assert not bool(np.any(np.abs(np.asarray(traj.pitch)) > math.radians(50)))  # it stays up
    assert np.asarray(traj.info.eta).shape[0] == np.asarray(traj.pitch).shape[0]
    # Leaning forward 0.01 rad at rest: the pitch loop drives the wheels forward under the body.
    tau_left, tau_right = ns["tau_left"], ns["tau_right"]
    assert tau_left == tau_right and 0.0 < tau_left <= 15.0
    assert ns["ctrl"].last_info["fault"] is None
