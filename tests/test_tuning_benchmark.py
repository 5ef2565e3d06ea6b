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
NEW = ("inverse_variance", "tune_recipe", "windowed", "windowed_adaptive", "evosax_sep_cma")
ARGS = ["--quick", "--plant", "longitudinal", "--methods",
        ",".join(("pathwise", "alpha_order", "pycma_ipop") + NEW), "--recipe-batch", "16",
        "--budget-s", "1000", "--max-iterations", "2"]


def _run(out, env, args=ARGS):
    res = subprocess.run([sys.executable, str(ROOT / "experiments" / "tuning_benchmark.py"),
                          "--out", str(out), *args], capture_output=True, text=True, env=env,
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
    assert len(res["runs"]) == 3 + len(NEW) and all(set(r) == RUN_KEYS for r in res["runs"])
    for r in res["runs"]:
        assert r["family"] == tb.FAMILY[r["method"]] and r["n_params"] == 6
    # R = 4 rows of B = 2 examples, H = 300 periods; a gradient counts one forward + one backward
    h, b, r_ = 300, 2, 4
    steps = {c["method"]: c["curve"][-1]["env_steps"] for c in res["curves"]}
    assert steps["pathwise"] == 2 * r_ * b * 2 * h
    assert steps["alpha_order"] == 2 * (r_ + 2 * r_) * b * h
    assert steps["pycma_ipop"] == 2 * 9 * b * h  # pycma's default population at n = 6: 4 + 3 ln 6
    assert steps["inverse_variance"] == steps["alpha_order"]  # both estimates at the same points
    assert steps["tune_recipe"] == 2 * 2 * r_ * b * 2 * h  # 16 examples a step: two calls of 8
    assert steps["windowed"] == steps["windowed_adaptive"] == steps["pathwise"]
    assert steps["evosax_sep_cma"] == 2 * 12 * b * h  # 9 rounded up to a multiple of R = 4
    logs = {c["method"]: c["log"] for c in res["curves"]}
    for m in tb.ANNEALED:  # tune.py's anneal starts at 0.1 and moves toward 0.01
        t = logs[m]["temperature"]
        assert len(t) == 2 and t[0] == 0.1 and 0.01 < t[1] < 0.1
    assert "temperature" not in logs["pathwise"]
    assert len(logs["inverse_variance"]["alpha"]) == 2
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


def test_the_env_step_budget_stops_a_run_and_drives_the_anneal(quick, tmp_path):
    _, env = quick  # the same compilation cache: nothing compiles again
    args = ["--quick", "--plant", "longitudinal", "--methods", "windowed",
            "--budget-env-steps", "10000", "--budget-s", "1000", "--evals", "2"]
    _run(tmp_path, env, args)
    rec = json.loads((tmp_path / "runs" / "n6_windowed_s0.json").read_text())
    per_step = 4 * 2 * 2 * 300  # R rows of B examples, a gradient: 2H
    # the run stops at the first iteration that reaches the budget: 3 steps (14 400 >= 10 000)
    assert rec["curve"][-1]["env_steps"] == 3 * per_step
    fractions = [k * per_step / 10000 for k in range(3)]
    expected = [0.1 * (0.01 / 0.1) ** f for f in fractions]
    assert rec["log"]["temperature"] == pytest.approx(expected, rel=1e-12)
    res = json.loads((tmp_path / "tuning.json").read_text())
    assert res["config"]["budget_env_steps"] == 10000 and res["config"]["window"] == 50


def test_sizes_and_method_lists_are_checked(tmp_path):
    args = tb.parse(["--out", str(tmp_path), "--sizes", "6,501", "--methods",
                     "pycma_ipop,pathwise,evosax_cma", "--methods-for", "6=windowed,evosax_cma"])
    # the full-covariance ES are left out above 300 parameters; --methods-for overrides size 6
    assert args.size_methods == {6: ["windowed", "evosax_cma"], 501: ["pathwise"]}
    assert tb.popsize_of(args, 6) == 12 and tb.popsize_of(args, 501) == 24  # 4 + ⌊3 ln n⌋ ↑ R
    for bad in (["--methods-for", "7=pathwise"], ["--methods-for", "6=nope"],
                ["--methods-for", "x=pathwise"], ["--budget-env-steps", "0"],
                ["--window", "0"], ["--sizes", "7"]):
        with pytest.raises(SystemExit):
            tb.parse(["--out", str(tmp_path), *bad])


def test_the_residual_size_starts_at_the_paper_law(quick, tmp_path):
    out, env = quick
    _run(tmp_path, env, ["--quick", "--plant", "longitudinal", "--sizes", "321", "--methods",
                         "windowed", "--budget-s", "1000", "--max-iterations", "1"])
    rec = json.loads((tmp_path / "runs" / "n321_windowed_s0.json").read_text())
    assert rec["n_params"] == 321 and len(rec["final_x"]) == 321
    paper6 = json.loads((out / "runs" / "paper.json").read_text())["heldout_exact_loss"]
    # the residual's output layer starts at zero: at its start it is the paper's law (float32
    # programs fused differently agree to rounding)
    assert rec["curve"][0]["heldout_exact_loss"] == pytest.approx(paper6, rel=1e-4)
    assert rec["curve"][-1]["iteration"] == 1 and all(
        abs(v) < 1e3 for v in rec["final_x"])  # one finite step


def test_summarise_only_rebuilds_the_result_from_runs_made_elsewhere(quick, tmp_path):
    out, env = quick
    before = json.loads((out / "tuning.json").read_text())
    _run(out, env, ARGS + ["--summarise-only"])
    after = json.loads((out / "tuning.json").read_text())
    def by_run(rows):  # the order of the runs is the order they were read or made
        return sorted(rows, key=lambda r: (r["n_params"], r["method"], r["seed"]))

    for k in ("runs", "curves"):
        assert by_run(after[k]) == by_run(before[k]), k
    for k in ("groups", "checks", "target_loss", "device", "config_hash"):
        assert after[k] == before[k], k
    assert "note" in after["compile_s"]
    res = subprocess.run([sys.executable, str(ROOT / "experiments" / "tuning_benchmark.py"),
                          "--out", str(tmp_path), *ARGS, "--summarise-only"],
                         capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode != 0 and "finished runs" in res.stderr
