"""Test configuration: float64 everywhere (as the reference tolerances assume) and a PRNG key."""

import importlib.metadata
import os

# The test run compiles with two XLA:CPU options, set before JAX starts so the xdist workers and
# every script the tests launch inherit them; compiles are most of the suite's time, and both
# leave the programs' run time as it was (measured on the 2-core CI machine, one program at a
# time, same day):
# - --xla_cpu_use_fusion_emitters=false, the older elemental emitters: a third less compile time
#   per program (the MJX reverse-mode rollout 44 -> 29 s, a tuning-loss gradient 13.5 -> 9.3 s);
# - --xla_backend_optimization_level=2, LLVM's -O2 instead of XLA's default -O3: a float32
#   Monte-Carlo chunk program 7.1 -> 4.6 s, a tuning-loss gradient 11.0 -> 10.2 s, the paper grid
#   2.2 -> 1.9 s (no change on the MJX gradient, whose compile is not in LLVM); its 512-sample
#   8 s run 8.8 s either way. Whole suite 968 -> 892 s.
# The programs are the same; float64 results agree to the last bits or within a few ulps,
# float32 closed loops drift within their rounding (4e-4 relative on a 1.5 s tuning loss). The
# committed results and the scripts run with XLA's defaults; TWIPJAX_TEST_XLA_DEFAULTS=1 runs the
# suite with them too. A flag the caller already set in XLA_FLAGS (to any value) stands. XLA
# aborts on a flag it does not know, so they are set only for the jaxlib series they were checked
# with (0.10).
SUITE_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=2")
if (os.environ.get("TWIPJAX_TEST_XLA_DEFAULTS", "0") != "1"
        and importlib.metadata.version("jaxlib").startswith("0.10.")):
    for _flag in SUITE_XLA_FLAGS:
        if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
            os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

# Property-based tests (tests/test_hostile_inputs.py) take their example counts as multiples of
# the profile's max_examples: "ci" (default) runs over 10 000 generated cases in total with a
# fixed seed; "nightly" (TWIPJAX_PROFILE=nightly) runs 20x as many with a fresh seed each time.
settings.register_profile("ci", max_examples=100, derandomize=True, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("nightly", max_examples=2000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
PROFILE = os.environ.get("TWIPJAX_PROFILE", "ci")
if PROFILE not in ("ci", "nightly"):
    raise ValueError(f"TWIPJAX_PROFILE={PROFILE!r}: expected 'ci' or 'nightly'")
settings.load_profile(PROFILE)

jax.config.update("jax_enable_x64", True)

# One persistent XLA compilation cache for the whole run: both xdist workers and every script the
# tests launch as a subprocess inherit JAX_COMPILATION_CACHE_DIR from the process that set it
# first (the xdist controller), and reuse each other's compiles of the same program instead of
# compiling it again. A fresh directory per test run; TWIPJAX_TEST_JAX_CACHE=0 turns it off.
if os.environ.get("TWIPJAX_TEST_JAX_CACHE", "1") != "0" and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import tempfile

    _cache = tempfile.mkdtemp(prefix="twipjax-test-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    jax.config.update("jax_compilation_cache_dir", _cache)


@pytest.fixture
def key():
    return jax.random.PRNGKey(20230422)


@pytest.fixture(scope="session")
def paper_grid_run():
    """The paper's 4 scenarios × 3 controllers on the full model: (cases, data, trajectories)."""
    from twipjax.dynamics.params import paper_robot
    from twipjax.optimize import reproduce

    robot = paper_robot()
    cases, data, ctrl = reproduce.grid(robot)
    traj = jax.jit(lambda d, c: reproduce.simulate_grid(robot, d, c))(data, ctrl)
    return cases, data, traj


# The longest test files first (their measured times in a whole-suite run on the 2-core CPU,
# longest first, from 255 s down to 59 s), then the rest in their collected order. xdist's
# `--dist loadfile` hands whole files to whichever worker is free, in collection order when
# given `--no-loadscope-reorder` (pyproject.toml; by default it reorders files by test count,
# which overrode this order until 2026-12-17), so the longest-first order keeps one worker from
# running a long file alone at the end (a simulation of the measured times: 1229 s
# alphabetically, 1185 s longest first, against 1184 s for a perfect split), and
# test_tune.py's quick run compiles before test_kill_resume.py's tune test reuses it.
# test_multiprocess.py (measured alone with -n 0 on the 2-core CPU while shared with other jobs
# at load 6-7: 152 s of wall time, 112 s of CPU in its processes) comes before
# test_kill_resume.py. test_c_float.py (about 50 s alone, its closed loops through the C
# runtime) comes beside test_hostile_inputs.py, test_docs.py (about 35 s) after
# test_robot_sensing.py. Only the order changes, never what runs.
LONGEST_FILES_FIRST = (
    "test_mjx.py", "test_monte_carlo.py", "test_switching.py", "test_tune.py", "test_tune_full.py",
    "test_multiprocess.py", "test_kill_resume.py", "test_tuning_benchmark.py", "test_benchmark.py",
    "test_worst_case_script.py", "test_full_closed_form.py", "test_adaptive_threshold_script.py",
    "test_realistic_studies.py", "test_c_float.py", "test_hostile_inputs.py",
    "test_monte_carlo_script.py", "test_robot_sensing.py", "test_docs.py",
    "test_controller_cli.py", "test_interface.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order kept within
