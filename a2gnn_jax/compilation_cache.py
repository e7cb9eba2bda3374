"""Compiled programs kept on disk between runs (JAX's persistent compilation cache).

    from a2gnn_jax import compilation_cache
    compilation_cache.enable()          # first thing in a tool's main

The network compiles once per padding-bucket combination (query and database point
counts, one or several database images a call): 6-14 s each on a 2-core CPU, paid again
by every new process. With the cache, a later run loads the compiled program instead
(`localize` of two photos against a small map: ~25 s -> ~14 s wall). The same program
runs either way: the outputs are identical.

Where (`folder`): `$A2GNN_COMPILATION_CACHE` (a folder, or `off` for none), else JAX's
own `$JAX_COMPILATION_CACHE_DIR` (left to JAX, with its own settings), else
`$XDG_CACHE_HOME/a2gnn_jax/xla` (`~/.cache/a2gnn_jax/xla`). JAX keys each entry by the
program, its compile options, the JAX / XLA version and the device, so an upgrade or
another machine never loads a stale one. An entry of the network is ~0.4 MB, one per
padding-bucket combination and model; nothing is evicted (JAX's size cap needs the
`filelock` package): delete the folder at any time. Only programs that took a second or more to compile are
written (JAX's default, `JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`: the network's, not
the small helpers').

Used by `localize`, `evaluate`, `map` and `train`; `bench` and `parity` leave it off
(they time compilation, or check a fresh one).
"""
from __future__ import annotations

import os
import pathlib
import sys
from typing import Optional

import jax

ENV = "A2GNN_COMPILATION_CACHE"
JAX_ENV = "JAX_COMPILATION_CACHE_DIR"
OFF = "off"


def folder() -> Optional[pathlib.Path]:
    """The cache folder the environment asks for (module doc), None when it is off or
    JAX's own variable names one (JAX then reads it itself)."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() == OFF:
        return None
    if value:
        return pathlib.Path(value).expanduser()
    if os.environ.get(JAX_ENV, "").strip():
        return None
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or pathlib.Path.home() / ".cache"
    return pathlib.Path(base) / "a2gnn_jax" / "xla"


def enable() -> Optional[pathlib.Path]:
    """Points JAX's persistent compilation cache at `folder()`; returns the folder, or
    None when none is used (off, JAX's own variable, or a folder that cannot be made:
    a warning on stderr, and the run goes on compiling as before). Call it before the
    first compilation."""
    target = folder()
    if target is None:
        return None
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        print(f"warning: compiled programs are not kept ({ENV} / cache folder {target}: "
              f"{error.strerror or error})", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", str(target))
    return target
