"""Scripts no other test runs: linear_analysis.py, freeze_paper.py, export_c.py and
native_mujoco.py, in process."""

import json
import sys
from pathlib import Path

import c_harness
import numpy as np
import pytest

from twipjax.control.frozen import FrozenController
from twipjax.dynamics.params import paper_robot, robot_to_dict

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import export_c  # noqa: E402
import freeze_paper  # noqa: E402
import linear_analysis  # noqa: E402
import native_mujoco  # noqa: E402


def _robot_file(tmp_path, **changes):
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(robot_to_dict(paper_robot(**changes))))
    return path


def test_linear_analysis_script_reports_the_paper_results(tmp_path):
    linear_analysis.main(["--out", str(tmp_path / "paper")])
    doc = json.loads((tmp_path / "paper" / "linear_analysis.json").read_text())
    poles = np.array(doc["closed_loop_poles"])
    assert doc["stable_with_paper_gains"] and np.all(poles[:, 0] < 0)
    assert doc["velocity_undershoot_mps"] < 0  # Fig. 3: the robot first rolls back (NMP zero)
    assert doc["max_forward_lean_deg"] > 0  # ... and leans forward to accelerate
    # §2.2's sign result: only the all-negative gain pattern can stabilise.
    stable = [r["signs"] for r in doc["sign_patterns"] if r["fraction_stable"] > 0]
    assert stable == [[-1, -1, -1, -1]]
    assert (tmp_path / "paper" / "fig3_step_response.png").stat().st_size > 10_000
    # --robot reaches the analysis: a 20 % longer pendulum moves every pole.
    linear_analysis.main(["--out", str(tmp_path / "long"), "--robot",
                          str(_robot_file(tmp_path, l=1.2 * paper_robot().l))])
    long = json.loads((tmp_path / "long" / "linear_analysis.json").read_text())
    assert long["robot"]["l"] == pytest.approx(1.2 * paper_robot().l)
    assert not np.allclose(np.sort_complex(poles @ [1, 1j]),
                           np.sort_complex(np.array(long["closed_loop_poles"]) @ [1, 1j]))


def test_freeze_then_export_gives_a_header_that_matches_the_runtime(tmp_path):
    robot = _robot_file(tmp_path, r=0.15, m_body=20.0)
    freeze_paper.main(["--out", str(tmp_path), "--mode", "mtte", "--robot", str(robot)])
    ctrl = FrozenController.load(tmp_path / "frozen_controller.json")
    assert ctrl.config.mode == "mtte" and ctrl.config.robot["r"] == 0.15
    assert ctrl.config.robot["m_body"] == 20.0
    export_c.main([str(tmp_path / "frozen_controller.json"), "--out", str(tmp_path / "c")])
    header = (tmp_path / "c" / "twip_controller.h").read_text()
    assert "static const TWIP_REAL TWIP_R = TWIP_C(0.15);" in header and "mode 'mtte'" in header
    # The exported header, compiled, reproduces the runtime of the frozen file.
    rng = np.random.default_rng(0)
    inputs = np.zeros((200, 11))
    inputs[:, 0] = 0.5
    inputs[:, 2] = inputs[:, 3] = np.cumsum(np.full(200, 0.5 / 0.15 * 1e-3))
    inputs[:, 4] = 0.02 + 0.002 * rng.standard_normal(200)
    inputs[:, 5] = 0.01 * rng.standard_normal(200)
    inputs[:, 8] = -9.81
    inputs[:, 9] = inputs[:, 10] = rng.uniform(-2, 2, 200)
    binary = c_harness.compile_harness(tmp_path / "build", header)  # the script's own header
    c_torques, faults = c_harness.run_binary(binary, inputs, (0.0, 0.0))
    py = np.array([ctrl.step(*row) for row in inputs])
    assert not faults.any() and np.abs(py).max() > 0.1
    np.testing.assert_allclose(c_torques, py, rtol=0, atol=1e-12)


def test_native_mujoco_script_reproduces_case_1_on_native_mujoco(tmp_path, capsys, monkeypatch):
    """The paper's acceleration ice on native MuJoCo (C) at 1 kHz: pid falls, proposed does not.
    --video without any GL backend is skipped with its reason (GLFW with no display would abort
    the process, so it is never tried)."""
    for name in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    out = tmp_path / "native"
    for mode in ("pid", "proposed"):
        native_mujoco.main(["--out", str(out), "--scenario", "acceleration", "--mode", mode,
                            "--video"])
    printed = capsys.readouterr().out
    docs = {m: json.loads((out / f"native_acceleration_{m}.json").read_text())
            for m in ("pid", "proposed")}
    for mode, doc in docs.items():
        assert doc["schema"] == "twipjax.native_run" and doc["version"] == 1
        assert doc["scenario"] == "acceleration" and doc["mode"] == mode
        assert doc["frozen_controller"]["mode"] == mode
        assert doc["frozen_controller"]["robot"]["m_body"] == paper_robot().m_body
        assert "git_commit" in doc["provenance"]
        assert doc["video"] is None
    assert printed.count("no display); skipping the video") == 2
    pid, proposed = docs["pid"], docs["proposed"]
    # pid falls after the speed step on the ice (t = 3 s); the proposed law stays up and leaves it
    assert pid["fell"] and 3.0 < pid["fall_time_s"] < 5.0 and pid["max_abs_pitch_deg"] > 50.0
    assert not proposed["fell"] and proposed["fall_time_s"] is None
    assert proposed["max_abs_pitch_deg"] < 15.0
    assert proposed["final_position_m"] > 8.0  # 10 s of the profile, across the ice patch
