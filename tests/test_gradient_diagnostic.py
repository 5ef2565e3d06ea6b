"""experiments/gradient_diagnostic.py: the variance/bias diagnostic end to end (--quick, the
longitudinal plant), its resume, and the reference's fall-jump split on synthetic pairs."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import gradient_diagnostic as gd  # noqa: E402


def _run(out, *extra):
    return subprocess.run([sys.executable, str(ROOT / "experiments" / "gradient_diagnostic.py"),
                           "--out", str(out), "--quick", "--plant", "longitudinal", *extra],
                          capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("diagnostic")
    res = _run(out)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return out, json.loads((out / "gradient_diagnostic.json").read_text())


def test_every_configuration_is_measured(quick):
    out, res = quick
    assert res["schema"] == gd.SCHEMA and res["version"] == gd.VERSION
    args = gd.parse(["--out", str(out), "--quick"])
    expected = {(c[0], c[1]) for c in gd.configurations(args)}
    assert {(r["estimator"], r["horizon"]) for r in res["rows"]} == expected
    assert ("window_10", 40) in expected and ("window_40", 40) not in expected  # K < H only
    assert ("pathwise_cold", 80) in expected and ("pathwise_cold", 40) not in expected
    for r in res["rows"]:
        assert r["samples"] + r["dropped"] == 4 and np.isfinite(r["variance"])
        assert r["bias"] >= 0 and r["noise_floor"] > 0
        np.testing.assert_allclose(r["mse_batch8"], r["bias"] ** 2 + r["variance"] / 8)
        assert -1 <= r["cosine_to_reference"] <= 1
    for ref in res["reference"]:
        np.testing.assert_allclose(np.add(ref["mean_fall_jumps"], ref["mean_without_fall_jumps"]),
                                   ref["mean"], rtol=1e-12, atol=1e-15)
        assert ref["pairs"] == 8
    # window 10 cuts a 40-period rollout: its gradient differs from the full pathwise one
    rows = {(r["estimator"], r["horizon"]): r for r in res["rows"]}
    assert rows[("window_10", 40)]["mean"] != rows[("pathwise", 40)]["mean"]
    assert rows[("adaptive", 40)]["contact_switch"] and rows[("window_10", 40)]["value"]
    assert (out / "gradient_diagnostic.png").stat().st_size > 0
    assert res["provenance"]["command"]


def test_a_rerun_resumes_from_the_partial_file(quick):
    out, res = quick
    part = json.loads((out / "partial.json").read_text())
    again = _run(out)
    assert again.returncode == 0
    res2 = json.loads((out / "gradient_diagnostic.json").read_text())
    assert res2["rows"] == res["rows"] and res2["reference"] == res["reference"]
    assert json.loads((out / "partial.json").read_text()) == part


def test_bad_arguments_are_refused(tmp_path):
    for bad in (["--horizons", "0,10"], ["--windows", "a"], ["--examples", "1"],
                ["--sigma", "0"], ["--examples", "40", "--chunk", "32"]):
        with pytest.raises(SystemExit):
            gd.parse(["--out", str(tmp_path), *bad])


def test_reference_split_puts_the_one_sided_falls_apart():
    rng = np.random.default_rng(0)
    eps = rng.normal(size=(6, 2))
    plus = np.array([0.005, 0.004, 2.0, 3.0, 0.006, 0.005])
    minus = np.array([0.004, 0.006, 0.004, 2.5, 0.005, np.nan])  # pair 2: one side fell
    st = gd.reference_stats(plus, minus, eps, 0.1)
    assert st["pairs"] == 5 and st["dropped"] == 1
    assert st["fall_pairs"] == 2 and st["fall_jump_pairs"] == 1  # pair 3 fell on both sides
    per = ((plus - minus) / 0.2)[:, None] * eps
    np.testing.assert_allclose(st["mean_fall_jumps"], per[2] / 5)
    np.testing.assert_allclose(st["mean_without_fall_jumps"], per[[0, 1, 3, 4]].sum(0) / 5)
    np.testing.assert_allclose(st["mean"], per[:5].mean(0))
