"""The train state: `TrainState`: step, parameters, Adam state, two counters (samples whose
loss was not finite, steps skipped for a non-finite gradient) and, with `train.ema_decay`,
a moving average of the parameters (what validation ranks and the export ships); a
pytree of arrays only, checkpointed as the dict `checkpoint_tree` makes of it."""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh

from a2gnn_jax.training.sharding import replicated


@flax.struct.dataclass
class TrainState:
    """Everything a step changes. All leaves are arrays (checkpoints: `checkpoint_tree`)."""

    step: jax.Array                # () int32, steps taken (skipped ones included)
    params: Any
    opt_state: Any
    nonfinite_samples: jax.Array   # () int32, samples left out for a non-finite loss
    skipped_steps: jax.Array       # () int32, steps not applied (non-finite gradient)
    ema_params: Any = None         # moving average of params (train.ema_decay > 0), else None


def create_train_state(params: Any, optimizer: optax.GradientTransformation,
                       ema: bool = False) -> TrainState:
    """Step 0 at `params`; with `ema` the moving average starts at `params` too (a warm
    start's weights: no bias correction needed)."""
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    zero = jnp.zeros((), jnp.int32)
    return TrainState(step=zero, params=params, opt_state=optimizer.init(params),
                      nonfinite_samples=zero, skipped_steps=zero,
                      ema_params=jax.tree.map(jnp.copy, params) if ema else None)


def checkpoint_tree(state: TrainState) -> dict:
    """The state as checkpoints hold it: a dict of its fields, without `ema_params` when
    the run keeps no average (so checkpoints of such runs keep the layout they had before
    averaging existed, and runs of either kind resume). `TrainState(**tree)` inverts it."""
    return {field.name: getattr(state, field.name) for field in dataclasses.fields(state)
            if getattr(state, field.name) is not None}


def evaluated_params(state: TrainState) -> Any:
    """The parameters that validation ranks and the export ships: the moving average
    when the run keeps one, else the trained parameters."""
    return state.params if state.ema_params is None else state.ema_params


def _tree_all_finite(tree: Any) -> jax.Array:
    """() bool: every entry of every leaf is finite."""
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves])) if leaves \
        else jnp.asarray(True)


@functools.lru_cache(maxsize=8)
def finite_check(mesh: Mesh) -> Callable[[TrainState], jax.Array]:
    """`check(state) -> () bool`: the parameters (and their moving average) are all
    finite. Jitted, one reduction over the parameters, dispatched after every step and
    read only at log points (no wait on the device in between)."""
    return jax.jit(lambda state: _tree_all_finite((state.params, state.ema_params)),
                   out_shardings=replicated(mesh))
