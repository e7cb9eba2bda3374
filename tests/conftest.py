"""Shared test fixtures.

The reference fixtures live outside the repo, in `$A2GNN_SHARED` (default: `../shared`
relative to the repo root). Locally a missing directory skips the tests that need it;
in CI (`CI` set) it is a failure, so a broken checkout cannot pass by skipping.
"""
from __future__ import annotations

import atexit
import fnmatch
import os
import pathlib
import shutil
import tempfile

import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]

# The test tiers. The default run (`python -m pytest -q`, pyproject's addopts: `-m 'not
# slow and not heavy'`) covers every module in at most 10 minutes on 2 cores. `heavy`:
# larger or slower variants of default tests (the same module is covered by a lighter
# one), run by .ci/run after the default run (`python -m pytest -q -m heavy`). `slow`
# (marked where the test is): the README's hour-long commands and the GPU check, run by
# hand (`-m slow`). The heavy tests are named here, in one place (node ids, fnmatch).
HEAVY = (
    "tests/test_distributed.py::test_two_processes_equal_one_process",
    "tests/test_training.py::test_microbatched_step_is_the_mean_of_chunk_gradients*",
    "tests/test_training.py::test_a_run_with_a_moving_average_validates_and_exports_it",
    "tests/test_training.py::test_moving_average_is_the_closed_form_and_skips_with_the_step",
    "tests/test_training.py::test_validation_matcher_is_evaluate_pys_matcher[[]rolls1-10]",
    "tests/test_training.py::test_a_resumed_run_keeps_pulling_toward_its_first_start",
    "tests/test_training.py::test_one_step_on_two_devices_is_the_global_batch_gradient",
    "tests/test_settings.py::test_nonfinite_parameters_stop_the_run_and_are_never_exported",
    "tests/test_readme.py::test_readme_command_runs[[]train.py_--config_configs_synthetic_quick*",
    "tests/test_readme.py::test_readme_command_runs[[]train.py_--config_configs_*_megadepth*",
    "tests/test_readme.py::test_readme_command_runs[[]parity_*",
    "tests/test_readme.py::test_readme_command_runs[[]plot_runs_quick]",   # trains first
    "tests/test_pruning.py::test_pruning_in_the_shared_query_layout",
    "tests/test_pruning.py::test_pruned_matcher_unites_a_second_pass_on_the_kept_keypoints[[]gomatch]",
    "tests/test_matcher_rolls.py::test_union_of_the_rolled_passes[[]gomatch-*",
    # The GoMatch configuration of the layouts' equivalences (the A2-GNN one stays).
    "tests/test_model.py::test_match_shared_query_in_steps_equals_repeated_query[[]gomatch-*",
    "tests/test_model.py::test_match_each_sample_is_each_sample_alone_and_skips_fillers[[]gomatch-*",
    "tests/test_precision.py::test_bfloat16_forward_close_to_float32[[]a2gnn]",
    "tests/test_parity.py::test_gradient_cases_match_reference_padded[[]parity_gomatch]",
    "tests/test_bench.py::test_cli_both_precisions_with_database_cache_and_query_rolls",
    "tests/test_bench.py::test_cli_training_smoke_run",
    "tests/test_ab_compare.py::*",
    # Two CPU devices in a subprocess (~30 s).
    "tests/test_bench_maps.py::test_sharded_database_on_two_devices_gives_the_one_device_shortlist_and_poses",
    # The evaluation's records of rolls and pruning (~30 s each: a compile of their own;
    # the passes themselves are checked in the default tier, test_matcher_rolls.py and
    # test_pruning.py).
    "tests/test_evaluation.py::test_query_rolls_are_recorded_and_add_matches",
    "tests/test_evaluation.py::test_query_pruning_is_recorded_and_adds_matches",
)


def is_heavy(nodeid: str) -> bool:
    return any(fnmatch.fnmatchcase(nodeid, pattern) for pattern in HEAVY)


@pytest.hookimpl(tryfirst=True)     # before `-m` deselects by marker
def pytest_collection_modifyitems(config, items):
    for item in items:
        if is_heavy(item.nodeid):
            item.add_marker(pytest.mark.heavy)


# LLVM's optimisation level for the tests' XLA programs, and LLVM's expensive passes off
# (XLA's own HLO passes, fusion included, are unchanged). Compiling dominates the tests
# on a CPU: level 0 cuts it by ~40 % (measured: the tiny train step 72 -> 43 s), the
# expensive passes off by another ~16 % (tests/test_model.py in one process 138 -> 116
# s); the programs compute the same operations, rounded in another order (the tiny
# model's loss agreed to 1e-7). The README's parity command runs at XLA's default level
# (`default_xla_env`), so parity is also proven for the program users run.
FAST_COMPILE_FLAG = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def _compile_fast_and_share() -> None:
    """Set before JAX is imported, inherited by the subprocesses (CLI tests): the compile
    level above, and one persistent XLA compilation cache for the whole run, since many
    tests compile the same programs (the released model at the same padded sizes) in
    fresh functions or processes. A user's own settings are left alone."""
    if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE_FLAG}".strip()
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return
    directory = tempfile.mkdtemp(prefix="a2gnn-tests-xla-cache-")
    atexit.register(shutil.rmtree, directory, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = directory
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


def default_xla_env(env: dict) -> dict:
    """`env` without the tests' compile level: a subprocess compiled as users run it."""
    env = dict(env)
    flags = env.get("XLA_FLAGS", "").replace(FAST_COMPILE_FLAG, "").strip()
    if flags:
        env["XLA_FLAGS"] = flags
    else:
        env.pop("XLA_FLAGS", None)
    return env


def subprocess_xla_flags(*flags: str) -> str:
    """XLA_FLAGS for a test subprocess that sets its own (e.g. its device count): `flags`,
    plus the tests' compile level when this run uses it."""
    compile_level = [FAST_COMPILE_FLAG] * (FAST_COMPILE_FLAG in os.environ.get("XLA_FLAGS", ""))
    return " ".join([*flags, *compile_level])


_compile_fast_and_share()


def shared_root() -> pathlib.Path:
    return pathlib.Path(os.environ.get("A2GNN_SHARED", REPO_ROOT.parent / "shared")).resolve()


def require_shared(relative: str) -> pathlib.Path:
    """Path of `relative` inside the shared fixtures; skip locally, fail in CI, if absent."""
    path = shared_root() / relative
    if not path.exists():
        message = f"shared fixture {path} not found (set A2GNN_SHARED)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session", autouse=True)
def scene_store_cache(tmp_path_factory):
    """Scene stores the tests build (data.scene_store) go to a temporary folder, not the
    user's cache; subprocesses inherit it."""
    before = os.environ.get("A2GNN_CACHE")
    os.environ["A2GNN_CACHE"] = str(tmp_path_factory.mktemp("a2gnn_cache"))
    yield
    if before is None:
        os.environ.pop("A2GNN_CACHE", None)
    else:
        os.environ["A2GNN_CACHE"] = before


@pytest.fixture(scope="session")
def shared_dir() -> pathlib.Path:
    return require_shared("")
