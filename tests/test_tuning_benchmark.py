"""experiments/tuning_benchmark.py: --quick end to end (schema, env-step accounting, resume,
reproducible from the seed), and the target / checks arithmetic on synthetic runs."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import tuning_benchmark as tb  # noqa: E402

RUN_KEYS = {"method", "family", "n_params", "seed", "device", "reached", "env_steps_to_target",
            "wall_s_to_target", "heldout_exact_loss", "heldout_survival"}
# a fixed number of iterations (the budget never binds), so the counts are exact
ARGS = ["--quick", "--plant", "longitudinal", "--methods", "pathwise,alpha_order,pycma_ipop",
        "--budget-s", "1000", "--max-iterations", "2"]


def _run(out, env):
    res = subprocess.run([sys.executable, str(ROOT / "experiments" / "tuning_benchmark.py"),
                          "--out", str(out), *ARGS], capture_output=True, text=True, env=env,
                         timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res.stdout


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("tuning_bench")
    cache = tmp_path_factory.mktemp("jax_cache")
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    _run(out, env)
    return out, env


def test_quick_run_schema_and_env_step_counts(quick):
    out, _ = quick
    res = json.loads((out / "tuning.json").read_text())
    assert res["schema"] == tb.SCHEMA and res["version"] == tb.VERSION
    assert res["target_loss"] >= 0.5 * res["paper_heldout_exact_loss"]
    assert len(res["runs"]) == 3 and all(set(r) == RUN_KEYS for r in res["runs"])
    for r in res["runs"]:
        assert r["family"] == tb.FAMILY[r["method"]] and r["n_params"] == 6
    # R = 4 rows of B = 2 examples, H = 300 periods; a gradient counts one forward + one backward
    h, b, r_ = 300, 2, 4
    steps = {c["method"]: c["curve"][-1]["env_steps"] for c in res["curves"]}
    assert steps["pathwise"] == 2 * r_ * b * 2 * h
    assert steps["alpha_order"] == 2 * (r_ + 2 * r_) * b * h
    assert steps["pycma_ipop"] == 2 * 9 * b * h  # pycma's default population at n = 6: 4 + 3 ln 6
    alpha = next(c for c in res["curves"] if c["method"] == "alpha_order")["log"]["alpha"]
    assert len(alpha) == 2 and all(0.0 <= a <= 1.0 for a in alpha)
    for name in ("loss_vs_env_steps.png", "loss_vs_wall.png"):
        assert (out / name).stat().st_size > 0


def test_resume_and_reproducible_from_the_seed(quick):
    out, env = quick
    path = out / "runs" / "n6_alpha_order_s0.json"
    before = json.loads(path.read_text())
    keep = json.loads((out / "runs" / "n6_pathwise_s0.json").read_text())
    path.unlink()
    _run(out, env)  # the other runs are read back; this one is run again
    after = json.loads(path.read_text())
    assert [c["heldout_exact_loss"] for c in after["curve"]] == \
        [c["heldout_exact_loss"] for c in before["curve"]]
    assert after["final_x"] == before["final_x"] and after["log"] == before["log"]
    assert json.loads((out / "runs" / "n6_pathwise_s0.json").read_text()) == keep


def _run_rec(method, n, seed, losses, env=(1, 2, 3)):
    return {"method": method, "n_params": n, "seed": seed, "device": "cpu", "heldout_survival": 1.0,
            "curve": [{"env_steps": e, "wall_s": e / 10, "heldout_exact_loss": v}
                      for e, v in zip(env, losses)]}


def test_target_rule_and_checks():
    paper = 1.0
    runs = [_run_rec("pathwise", 51, s, [1.0, 0.4, 0.3], env=(0, 10, 20)) for s in range(3)]
    runs += [_run_rec("pycma_ipop", 51, s, [1.0, 0.45, 0.42], env=(0, 200, 400)) for s in range(3)]
    target, best, table, groups, checks = tb.summarise(paper, runs, 1.0)
    assert target == 0.5 and best == pytest.approx(0.3)  # 0.5 x paper is the larger
    pw = next(g for g in groups if g["method"] == "pathwise")
    cm = next(g for g in groups if g["method"] == "pycma_ipop")
    assert pw["median_env_steps_to_target"] == 10 and cm["median_env_steps_to_target"] == 200
    c = checks["51"]
    assert c["env_steps_ratio_es_over_gradient"] == pytest.approx(20.0)
    assert c["wall_ratio_es_over_gradient"] == pytest.approx(20.0)
    assert c["moonshot"] and c["gradient_no_worse_at_budget"]
    # nobody reaches 0.5 x paper: the target is the best method's median best loss
    runs2 = [_run_rec("pathwise", 6, s, [1.0, 0.8, 0.7 + 0.01 * s]) for s in range(3)]
    target2, best2, table2, _, checks2 = tb.summarise(paper, runs2, 1.0)
    assert target2 == pytest.approx(0.71) and sum(r["reached"] for r in table2) == 2
    assert not checks2["6"]["moonshot"]  # below 50 parameters
    # a method at the target from its first point (0 env-steps): the ratios are undefined, not
    # a division by zero
    runs3 = [_run_rec("pathwise", 51, s, [0.3, 0.3, 0.3], env=(0, 10, 20)) for s in range(3)]
    runs3 += [_run_rec("pycma_ipop", 51, s, [1.0, 0.3, 0.3], env=(0, 200, 400)) for s in range(3)]
    c3 = tb.summarise(paper, runs3, 1.0)[4]["51"]
    assert c3["best_gradient_by_env_steps"] == ["pathwise", 0]
    assert c3["env_steps_ratio_es_over_gradient"] is None and not c3["moonshot"]
