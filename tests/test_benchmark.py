import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_quick_benchmark_writes_its_schema(tmp_path):
    # MJX is benchmarked by the full run; its correctness is covered by tests/test_mjx.py
    subprocess.run([sys.executable, str(ROOT / "experiments" / "benchmark.py"), "--quick",
                    "--skip-mjx", "--repeats", "1", "--host-devices", "2", "--out", str(tmp_path)],
                   check=True, capture_output=True, text=True)
    doc = json.loads((tmp_path / "benchmark.json").read_text())
    assert doc["machine"]["devices"] == 2  # --host-devices 2 split the host
    assert all(r["devices"] == 2 for r in doc["analytic_longitudinal"] if r["batch"] % 2 == 0)
    assert doc["schema"] == "twipjax.benchmark" and doc["version"] == 1
    assert {"cpu", "cores", "gpu", "jax_backend"} <= set(doc["machine"])
    for key in ("analytic_longitudinal", "analytic_full"):
        for row in doc[key]:
            assert {"plant", "batch", "steps", "env_steps_per_s", "compile_and_first_s",
                    "flops_per_env_step"} <= set(row)
            assert row["env_steps_per_s"] > 0
    assert doc["gradient"]["grad_env_steps_per_s"] > 0
    assert [g["plant"] for g in doc["gradient_full"]] == ["full"]  # through the full model
    assert doc["ratios"]["full_grad_over_forward_time"][0] > 0
    assert doc["frozen_latency"]["python_us_per_step"] > 0
    lat = doc["step_latency"]
    assert lat["python"]["calls"] == 10_000 and "2 s (2000 periods" in lat["inputs"]
    for r in [lat["python"], *lat["c"].values()]:  # a distribution, in order
        assert 0 < r["median_ns"] <= r["p99_ns"] <= r["p99_99_ns"] <= r["max_ns"]
    assert set(lat["c"]) == {"double", "float"}
    for real, r in lat["c"].items():
        assert r["calls"] == 100_000 and r["timer_pair_median_ns"] <= r["median_ns"]
        check = r["allocation_check"]
        assert check["allocators_called"] == [], (real, check)  # the step allocates nothing
        assert set(check["undefined_symbols"]) <= {"sin", "cos", "sincos", "sinf", "cosf", "sincosf",
                                                   "floor", "fabs", "fabsf"}, check
        assert 0 < check["step_stack_bytes"] < 4096
    assert doc["dtype"] == "float32" and "scenario" in doc
    assert set(doc["ratios"]) >= {"analytic_longitudinal_over_native_mujoco",
                                  "grad_over_forward_time_per_env_step"}
    tuning = doc["tuning_to_fixed_loss"]
    assert tuning["target_loss"] == pytest.approx(0.8 * tuning["paper_monitor_loss"])
    for method in ("gradient", "cma_es"):
        curve = tuning[method]["curve"]
        assert curve and all(c["env_steps"] > 0 and c["wall_s"] > 0 for c in curve)
        assert [c["env_steps"] for c in curve] == sorted(c["env_steps"] for c in curve)
        reached = [c for c in curve if c["monitor"] <= tuning["target_loss"]]
        assert tuning[method]["reached"] == bool(reached)
