"""Shared test fixtures.

The reference fixtures live outside the repo, in `$A2GNN_SHARED` (default: `../shared`
relative to the repo root). Locally a missing directory skips the tests that need it;
in CI (`CI` set) it is a failure, so a broken checkout cannot pass by skipping.
"""
from __future__ import annotations

import os
import pathlib

import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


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
