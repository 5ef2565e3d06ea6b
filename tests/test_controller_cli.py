"""``--controller module:object``: a user law through monte_carlo.py, sensor_tolerance.py and
tune.py (experiments/_controllers.py).

Tiny runs in-process (40 samples of 0.3 s, one sensor channel on one profile, tune.py --quick
with 3 steps); the suite's compilation cache (tests/conftest.py) serves the repeated programs.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from experiment_scripts import load_script

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    return load_script(name, f"experiments_{name}_cli")


mc_script = _load("monte_carlo")
st_script = _load("sensor_tolerance")
tune_script = _load("tune")

LQR = "twipjax.control.lqr:LQR_TRACTION"
RESIDUAL = "twipjax.control.residual:RESIDUAL"
PD_MODULE = "twip_cli_test_pd_law"
PD = f"{PD_MODULE}:PD"
PD_SOURCE = '''"""A user law written for tests/test_controller_cli.py: PD on the pitch, no velocity loop."""

from typing import Any, NamedTuple

import jax.numpy as jnp

from twipjax.control.interface import Controller


class PDParams(NamedTuple):
    kp: Any  # () N·m/rad
    kd: Any  # () N·m·s/rad


def pd_init(measurement, params):
    return jnp.zeros(())  # a period counter: the law's own state


def pd_step(state, measurement, reference, params, temperature):
    tau = params.kp * measurement.pitch + params.kd * measurement.pitch_rate  # lean: drive under
    return state + 1.0, jnp.stack([0.5 * tau, 0.5 * tau]), ()


PD = Controller(init=pd_init, step=pd_step, params=PDParams(kp=120.0, kd=15.0), name="pd_pitch")
NAMED_PROPOSED = PD.replace(name="proposed")
NOT_A_LAW = 3.0
'''
SAMPLES = 40
# |initial pitch| beyond the 50° fall angle fails at once (tests/test_monte_carlo_script.py)
MC_BASE = ["--samples", str(SAMPLES), "--duration", "0.3", "--seed", "3", "--no-figures",
           "--x64", "--set", "initial_pitch_deg=[-60,60]"]


@pytest.fixture(autouse=True)
def keep_x64():
    """The scripts set jax_enable_x64; restore the session's setting (conftest: True)."""
    before = jax.config.read("jax_enable_x64")
    yield
    jax.config.update("jax_enable_x64", before)


@pytest.fixture(scope="module")
def user_module(tmp_path_factory):
    """A user's module on sys.path holding the PD law (as ``mylaw.py`` next to a user's run)."""
    folder = tmp_path_factory.mktemp("user_laws")
    (folder / f"{PD_MODULE}.py").write_text(PD_SOURCE)
    sys.path.insert(0, str(folder))
    yield folder
    sys.path.remove(str(folder))
    sys.modules.pop(PD_MODULE, None)


def _mc(out, *extra):
    mc_script.main(["--out", str(out), *MC_BASE, *extra])
    with np.load(out / "samples.npz") as z:
        return json.loads((out / "summary.json").read_text()), dict(z)


@pytest.fixture(scope="module")
def mc_runs(tmp_path_factory, user_module):
    """{label: (dir, summary, samples)}: the proposed law with LQR and the PD law, alone, and
    the PD law alone (``--controllers ""``), all on the same 40 samples."""
    before = jax.config.read("jax_enable_x64")
    tmp = tmp_path_factory.mktemp("mc_cli")
    flags = {"with_users": ["--controllers", "proposed", "--controller", LQR, "--controller", PD],
             "plain": ["--controllers", "proposed"],
             "pd_only": ["--controllers", "", "--controller", PD]}
    try:
        return {k: (tmp / k, *_mc(tmp / k, *v)) for k, v in flags.items()}
    finally:
        jax.config.update("jax_enable_x64", before)


def test_user_laws_join_the_study_and_the_paper_law_keeps_its_bits(mc_runs):
    _, s, z = mc_runs["with_users"]
    _, plain_s, plain = mc_runs["plain"]
    names = ["proposed", "lqr_traction", "pd_pitch"]
    assert list(s["controllers"]) == names and list(z["controllers"]) == names
    assert s["config"]["controllers"] == names
    assert [u["spec"] for u in s["config"]["user_controllers"]] == [LQR, PD]
    pd = s["config"]["user_controllers"][1]
    assert pd["name"] == "pd_pitch" and pd["params"] == {"kp": 120.0, "kd": 15.0}
    assert pd["dt"] == 0.001
    assert s["config_hash"] != plain_s["config_hash"]
    # the user laws in their own programs leave the paper's law exactly as it was
    assert s["controllers"]["proposed"] == plain_s["controllers"]["proposed"]
    for k, v in plain.items():
        if k.startswith("param_"):
            np.testing.assert_array_equal(z[k], v, err_msg=k)
        elif k.startswith("out_"):
            assert z[k].shape == (SAMPLES, 3)
            np.testing.assert_array_equal(z[k][:, :1], v, err_msg=k)
    # each law's steps are counted: 64 simulated samples (2 lanes) x 3 laws x 300 periods
    assert s["steps"] == 300 and s["steps_per_controller"] == dict.fromkeys(names, 300)
    assert s["env_steps"] == 64 * 3 * 300 and plain_s["env_steps"] == 64 * 300
    assert "steps_per_controller" not in plain_s and "user_controllers" not in plain_s["config"]
    # three different laws, three different closed loops (not copies of one column)
    rms = z["out_tracking_rms"]
    ok = ~z["out_fell"][:, 0]
    for a, b in ((1, 0), (2, 0), (2, 1)):
        assert np.mean(rms[ok, a] != rms[ok, b]) > 0.8, (a, b)
    for c, name in enumerate(names):  # summary.json counts each column as samples.npz holds it
        fell = z["out_fell"][:, c] | z["out_diverged"][:, c]
        assert s["controllers"][name]["survived"] == int((~fell).sum())


def test_a_law_from_a_user_module_runs_alone_and_balances(mc_runs):
    _, s, z = mc_runs["pd_only"]
    _, _, combined = mc_runs["with_users"]
    assert list(s["controllers"]) == ["pd_pitch"] and s["config"]["controller_params"] == []
    for k in z:
        if k.startswith("out_"):  # the same samples, the same law: the same bits in any company
            np.testing.assert_array_equal(z[k][:, 0], combined[k][:, 2], err_msg=k)
    theta0 = np.degrees(np.abs(z["param_initial_pitch"]))
    fell = z["out_fell"][:, 0]
    assert np.all(fell[theta0 > 50.0])  # past the fall angle at the start
    assert theta0[theta0 < 30.0].size >= 15 and not np.any(fell[theta0 < 30.0])  # PD holds these
    # and it leans back: the largest |pitch| of a run within 0.1° of the initial one
    held = theta0 < 30.0
    np.testing.assert_array_less(np.degrees(z["out_max_abs_pitch"][held, 0]), theta0[held] + 0.1)


def test_resume_needs_the_same_controller_flags(mc_runs, tmp_path):
    src, s, _ = mc_runs["with_users"]
    out = tmp_path / "copy"
    shutil.copytree(src, out)
    again, _ = _mc(out, "--controllers", "proposed", "--controller", LQR, "--controller", PD)
    assert again["env_steps"] == 0 and again["controllers"] == s["controllers"]  # all on disk
    for flags in (["--controller", LQR], ["--controller", PD, "--controller", LQR], []):
        with pytest.raises(SystemExit, match="different configuration"):
            mc_script.main(["--out", str(out), *MC_BASE, "--controllers", "proposed", *flags])


@pytest.mark.parametrize("flags,message", [
    (["--controller", "nonsense"], r"^--controller 'nonsense': expected MODULE:OBJECT"),
    (["--controller", "no_such_module_xyz:LAW"],
     r"^--controller no_such_module_xyz:LAW: cannot import 'no_such_module_xyz'"),
    (["--controller", "twipjax.control.lqr:NOPE"], r"has no 'NOPE'"),
    (["--controller", f"{PD_MODULE}:NOT_A_LAW"], r"NOT_A_LAW is a float, not a Controller"),
    (["--controller", f"{PD_MODULE}:NAMED_PROPOSED"], r"name 'proposed' is taken"),
    (["--controller", PD, "--controller", PD], r"also the name of --controller"),
])
def test_bad_specs_stop_before_any_jit(flags, message, tmp_path, user_module, monkeypatch):
    def no_jit(*args, **kwargs):
        raise AssertionError("jit before the --controller flags were checked")

    for script, argv in ((mc_script, ["--samples", "4", *MC_BASE[2:]]),
                         (st_script, ["--quick", "--no-figures"]),
                         (tune_script, ["--quick"])):
        expected = message
        if script is tune_script and flags.count("--controller") > 1:
            expected = r"^--controller: tune.py tunes one controller at a time"
        elif script is tune_script and "NAMED_PROPOSED" in flags[-1]:
            continue  # tune.py runs no built-in law under a name: "proposed" is free there
        monkeypatch.setattr(jax, "jit", no_jit)
        with pytest.raises(SystemExit, match=expected):
            script.main(["--out", str(tmp_path / "out"), *flags, *argv])
        monkeypatch.undo()
    assert not (tmp_path / "out" / "run.json").exists()


def test_a_bad_spec_is_one_line_on_stderr(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "experiments" / "monte_carlo.py"),
                          "--samples", "4", "--out", str(tmp_path / "out"),
                          "--controller", "no_such_module_xyz:LAW"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 1 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("--controller no_such_module_xyz:LAW: "), lines


@pytest.mark.slow
def test_sensor_tolerance_draws_the_user_curve(tmp_path, monkeypatch, user_module, capsys):
    """One channel (encoder resolution) on one profile for the proposed law and the PD law."""
    from twipjax.control.controller import paper_controller

    levels = (2.0**18, 2.0**9)
    monkeypatch.setattr(st_script, "PROFILES", ("acceleration",))
    monkeypatch.setattr(st_script, "levels_of", lambda quick: {"encoder_cpr": levels})
    monkeypatch.setattr(st_script, "controllers",
                        lambda robot, tuned: ({"proposed": paper_controller("proposed",
                                                                            model=robot)}, None))
    argv = ["--trials", "8", "--duration", "0.3", "--seed", "11"]
    st_script.main(["--out", str(tmp_path / "users"), *argv, "--controller", PD])
    st_script.main(["--out", str(tmp_path / "plain"), *argv, "--no-figures"])
    doc = json.loads((tmp_path / "users" / "tolerance.json").read_text())
    plain = json.loads((tmp_path / "plain" / "tolerance.json").read_text())
    assert doc["controllers"] == ["proposed", "pd_pitch"] and plain["controllers"] == ["proposed"]
    assert doc["user_controllers"][0]["spec"] == PD and "user_controllers" not in plain
    assert doc["modes"] == plain["modes"] == {"proposed": 2}
    curve = doc["curves"]["encoder_cpr"]["pd_pitch"]
    assert curve["levels"] == list(levels) and len(curve["survival"]) == 2
    for rate, (lo, hi) in zip(curve["survival"], curve["wilson95"]):
        assert lo <= rate <= hi
    # the PD law reads no encoder: the same survival at 2^18 and 2^9 counts per revolution
    assert curve["survival"][0] == curve["survival"][1]
    assert doc["target"]["survival"]["pd_pitch"]["acceleration"]["trials"] == 8
    # the paper's law is unchanged by the user law beside it
    assert doc["curves"]["encoder_cpr"]["proposed"] == plain["curves"]["encoder_cpr"]["proposed"]
    assert doc["target"]["survival"]["proposed"] == plain["target"]["survival"]["proposed"]
    assert "pd_pitch" in (tmp_path / "users" / "cliffs.md").read_text()
    assert (tmp_path / "users" / "tolerance_curves.png").stat().st_size > 0
    # partial.json's resume key holds the user laws: the same flags resume without simulating,
    # other flags are refused
    def no_call(*args, **kwargs):
        return lambda *a, **k: pytest.fail("a finished cell was simulated again")

    monkeypatch.setattr(jax, "jit", no_call)
    st_script.main(["--out", str(tmp_path / "users"), *argv, "--controller", PD, "--no-figures"])
    again = json.loads((tmp_path / "users" / "tolerance.json").read_text())
    assert again["curves"] == doc["curves"] and again["target"] == doc["target"]
    with pytest.raises(SystemExit, match="different configuration"):
        st_script.main(["--out", str(tmp_path / "users"), *argv, "--no-figures"])


TUNE = ["--controller", RESIDUAL, "--quick", "--steps", "3", "--checkpoint-every", "1"]


@pytest.mark.slow
def test_tune_any_controller_descends_resumes_bit_for_bit_and_freezes(tmp_path):
    from twipjax.control import frozen

    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    tune_script.main(["--out", str(straight), *TUNE, "--stop-after", "3"])  # training only
    tune_script.main(["--out", str(resumed), *TUNE, "--stop-after", "1"])
    assert json.loads((resumed / "checkpoint.json").read_text())["step"] == 1
    tune_script.main(["--out", str(resumed), *TUNE, "--resume"])  # steps 1-2, then evaluation
    a = json.loads((straight / "checkpoint.json").read_text())
    b = json.loads((resumed / "checkpoint.json").read_text())
    assert a["step"] == b["step"] == 3 and a["config_hash"] == b["config_hash"]
    for key in ("params", "opt_state", "history"):
        assert a[key] == b[key], key  # bit for bit through JSON
    s = json.loads((resumed / "summary.json").read_text())
    assert s["schema"] == "twipjax.tune_controller" and s["config"]["controller"] == RESIDUAL
    assert s["history"] == b["history"] and s["tuned_u"] == b["params"]
    assert s["config"]["tuned_coordinates"] == len(b["params"]) == (8 + 2) * 32 + 1
    assert s["provenance"]["git_commit"] is None or len(s["provenance"]["git_commit"]) == 40
    # the residual starts at zero and tuning moved only its MLP
    assert s["initial_params"]["mlp"]["w2"] == [0.0] * 32
    assert np.any(np.array(s["tuned_params"]["mlp"]["w2"]) != 0)
    assert s["tuned_params"]["base"] == s["initial_params"]["base"]
    np.testing.assert_allclose(s["tuned_params"]["mlp"]["w2"], b["params"][8 * 32 + 32:-1],
                               rtol=0, atol=0)
    # descent on the training batch (quick: one fixed batch), on the exact law too
    first = s["first_batch_exact_loss"]
    assert first["tuned"] < first["initial"], first
    assert s["history"][-1]["loss"] < s["history"][0]["loss"]  # the smooth training loss
    # at its start the residual law is the paper's: the same held-out loss to float32 rounding
    held = s["held_out_exact_loss"]
    assert set(held) == set(s["held_out"]) == {"initial", "tuned", "cma_es_best", "paper_proposed"}
    assert held["initial"] == pytest.approx(held["paper_proposed"], rel=1e-2)
    assert s["held_out_distribution"]["seed"] == 1000 and s["held_out"]["tuned"]["samples"] == 64
    assert s["cma_es_history"][-1]["env_steps"] >= 3 * 2 * 1500  # CMA-ES: the same budget
    assert (resumed / "loss_history.png").stat().st_size > 0
    if getattr(frozen, "config_from_controller", None) is None:
        assert s["frozen"] is None and "config_from_controller" in s["frozen_reason"]
    else:
        assert s["frozen"] == str(resumed / "frozen_controller.json"), s["frozen_reason"]
        doc = json.loads((resumed / "frozen_controller.json").read_text())
        np.testing.assert_array_equal(doc["residual"]["w2"], s["tuned_params"]["mlp"]["w2"])
        frozen.FrozenController.load(resumed / "frozen_controller.json")
