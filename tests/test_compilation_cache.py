"""`compilation_cache`: where compiled programs are kept (the environment's choice, case
by case), a folder that cannot be made, and a second process that loads what the first
wrote and computes the same."""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

from a2gnn_jax import compilation_cache

ENVS = (compilation_cache.ENV, compilation_cache.JAX_ENV, "XDG_CACHE_HOME")


@pytest.mark.parametrize("env, expected", [
    ({compilation_cache.ENV: "off"}, None),
    ({compilation_cache.ENV: "OFF", compilation_cache.JAX_ENV: "/j"}, None),
    ({compilation_cache.ENV: "/x/cache"}, "/x/cache"),
    ({compilation_cache.ENV: "/x/cache", compilation_cache.JAX_ENV: "/j"}, "/x/cache"),
    ({compilation_cache.JAX_ENV: "/j"}, None),            # JAX reads its own variable
    ({"XDG_CACHE_HOME": "/xdg"}, "/xdg/a2gnn_jax/xla"),
    ({}, "HOME/.cache/a2gnn_jax/xla"),
])
def test_folder_follows_the_environment(monkeypatch, tmp_path, env, expected):
    for name in ENVS:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    found = compilation_cache.folder()
    if expected is None:
        assert found is None
    else:
        assert found == pathlib.Path(expected.replace("HOME", str(tmp_path)))


def test_a_folder_that_cannot_be_made_warns_and_keeps_nothing(monkeypatch, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv(compilation_cache.ENV, str(blocker / "cache"))
    assert compilation_cache.enable() is None
    assert "compiled programs are not kept" in capsys.readouterr().err


SCRIPT = """
import json, pathlib, sys
import jax, jax.numpy as jnp
from a2gnn_jax import compilation_cache
folder = compilation_cache.enable()
x = jnp.linspace(-3.0, 3.0, 4096).reshape(64, 64)
y = jax.jit(lambda a: jnp.tanh(a @ a.T) @ jnp.sin(a) + jnp.cumsum(a, axis=1))(x)
print("RESULT " + json.dumps({"folder": str(folder), "sum": float(y.sum()),
                              "first": y[0, :4].tolist(),
                              "entries": sorted(p.name for p in folder.iterdir())}))
"""


def test_a_second_process_loads_the_first_ones_programs(tmp_path):
    env = {key: value for key, value in os.environ.items() if key not in ENVS}
    env[compilation_cache.ENV] = str(tmp_path / "xla")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"   # the tiny program is kept too
    runs = []
    for _ in range(2):
        done = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                              text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        line = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")][-1]
        runs.append(json.loads(line[len("RESULT "):]))
    first, second = runs
    assert first["folder"] == str(tmp_path / "xla")
    assert any("jit_" in name for name in first["entries"])
    assert second["entries"] == first["entries"]        # loaded, nothing compiled anew
    assert second["sum"] == first["sum"] and second["first"] == first["first"]
