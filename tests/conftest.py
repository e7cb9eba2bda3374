"""Shared test fixtures.

The reference fixtures live outside the repo, in `$A2GNN_SHARED` (default: `../shared`
relative to the repo root). Locally a missing directory skips the tests that need it;
in CI (`CI` set) it is a failure, so a broken checkout cannot pass by skipping.
"""
from __future__ import annotations

import atexit
import os
import pathlib
import shutil
import tempfile

import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


# LLVM's optimisation level for the tests' XLA programs (XLA's own HLO passes, fusion
# included, are unchanged). Compiling dominates the tests on a CPU and level 0 cuts it by
# ~40 % (measured: the tiny train step 72 -> 43 s); the programs compute the same
# operations, rounded in another order (the tiny model's loss agreed to 1e-7). The
# README's parity command runs at XLA's default level (`default_xla_env`), so parity is
# also proven for the program users run.
FAST_COMPILE_FLAG = "--xla_backend_optimization_level=0"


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
