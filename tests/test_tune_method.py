"""experiments/tune.py --method: the training estimator (pathwise or windowed backpropagation
with the LQR value), its config entries and its checkpoint; one step of each, stopped there."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import tune  # noqa: E402

from twipjax.dynamics.params import paper_robot  # noqa: E402


def _step(out, *extra):
    res = subprocess.run([sys.executable, str(ROOT / "experiments" / "tune.py"), "--out", str(out),
                          "--quick", "--steps", "3", "--stop-after", "1", *extra],
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    return json.loads((out / "checkpoint.json").read_text())


def test_parse_and_truncation_of_each_method(tmp_path):
    robot = paper_robot()
    args = tune.parse(["--out", str(tmp_path)])
    # the measured winners: CMA-ES at the paper path's 6 parameters, the adaptive windows for a
    # user law (--controller)
    assert tune.DEFAULT_METHOD == "auto" and args.method == "cma" and args.window == 200
    assert tune.parse(["--out", str(tmp_path), "--controller",
                       "twipjax.control.residual:RESIDUAL"]).method == "windowed_adaptive"
    for method in tune.METHODS:
        a = tune.parse(["--out", str(tmp_path), "--method", method, "--window", "50"])
        tr = tune.truncation_of(a, robot)
        if method == "pathwise":
            assert tr is None and tune.method_config(a) == {}  # earlier runs' hashes hold
        elif method == "cma":
            assert tr is None and tune.method_config(a) == {"method": "cma"}
        else:
            assert tr.window == 50 and tr.contact_switch == (method == "windowed_adaptive")
            assert tr.value.shape == (4, 4) and float(tr.value[0, 0]) > 0
            assert tune.method_config(a) == {"method": method, "window": 50}
    for bad in (["--method", "nope"], ["--window", "0"]):
        with pytest.raises(SystemExit):
            tune.parse(["--out", str(tmp_path), *bad])


def test_windowed_training_takes_another_step_from_the_same_loss(tmp_path):
    a = _step(tmp_path / "pathwise", "--method", "pathwise")
    b = _step(tmp_path / "windowed", "--method", "windowed", "--window", "100")
    assert a["step"] == b["step"] == 1
    # the loss's value is the same (the value enters the gradient only) up to float32: the two
    # programs fuse differently and the closed loop amplifies the last bits (measured 2.8e-5);
    # the update is not the same
    assert b["history"][0]["loss"] == pytest.approx(a["history"][0]["loss"], rel=2e-4)
    assert not np.allclose(a["params"], b["params"], rtol=0, atol=1e-7)
    assert a["config_hash"] != b["config_hash"]  # a resume across methods is refused


def test_cma_method_resumes_by_replaying_its_generations(tmp_path):
    full = _step(tmp_path / "full", "--method", "cma", "--steps", "40", "--stop-after", "3")
    _step(tmp_path / "cut", "--method", "cma", "--steps", "40", "--stop-after", "1")
    resumed = _step(tmp_path / "cut", "--method", "cma", "--steps", "40", "--stop-after", "3",
                    "--resume")
    assert full["step"] == resumed["step"] == 3
    # replaying the stored fitness restores pycma's state: the same populations, bit for bit
    assert resumed["history"] == full["history"] and resumed["params"] == full["params"]
    assert [h["popsize"] for h in full["history"]] == [9, 9, 9]  # 4 + ⌊3 ln 6⌋
    assert full["history"][0]["env_steps"] == 9 * 2 * 1500  # quick: batch 2, 1500 periods
    assert full["params"] != full["history"][0]["fitness"]


def test_training_distribution_of_each_plant():
    from twipjax.optimize import monte_carlo as mc
    from twipjax.optimize import tuning as tu

    dist, yaw = tu.training_distribution("longitudinal")
    assert dist == mc.Distributions() and yaw == (0.0, 0.0)
    dist, yaw = tu.training_distribution("full")
    assert dist == mc.Distributions()._replace(one_wheel_prob=0.5) and yaw == (-1.0, 1.0)
    assert mc.FULL_PLANT_ONE_WHEEL_PROB == 0.5 and mc.FULL_PLANT_YAW_RATE_REF == (-1.0, 1.0)
