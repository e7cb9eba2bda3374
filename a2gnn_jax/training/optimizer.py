"""The optimizer of a run: `OptimizerSettings` (the optimizer part of `TrainConfig`), the
learning-rate schedule, the pull toward the starting weights and `make_optimizer`."""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax


@dataclasses.dataclass(frozen=True)
class OptimizerSettings:
    """The optimizer part of `TrainConfig` (hashable: it keys the compiled steps)."""

    optimizer: str = "adam"
    lr: float = 1e-3
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    decay_steps: int = 0
    final_lr_fraction: float = 0.0
    clip_grad_norm: float = 0.0
    anchor_weight: float = 0.0

    @classmethod
    def of(cls, train_config) -> "OptimizerSettings":
        return cls(**{field.name: getattr(train_config, field.name)
                      for field in dataclasses.fields(cls)})


def learning_rate_schedule(settings: OptimizerSettings) -> optax.Schedule:
    """Step -> learning rate: optional linear warm-up, then constant or cosine decay."""
    if settings.lr_schedule == "warmup_cosine":
        return optax.warmup_cosine_decay_schedule(
            init_value=0.0, peak_value=settings.lr, warmup_steps=settings.warmup_steps,
            decay_steps=settings.decay_steps,
            end_value=settings.lr * settings.final_lr_fraction)
    if settings.warmup_steps:
        return optax.join_schedules(
            [optax.linear_schedule(0.0, settings.lr, settings.warmup_steps),
             optax.constant_schedule(settings.lr)], [settings.warmup_steps])
    return optax.constant_schedule(settings.lr)


class StartAnchorState(NamedTuple):
    """The parameters a run started from (`pull_toward_start`)."""

    start_params: Any


def pull_toward_start(weight: float) -> optax.GradientTransformation:
    """Adds weight * (params - start) to the updates, start being the parameters the
    state was initialised on: placed before the learning-rate scaling, as AdamW places its
    decay toward zero, it pulls fine-tuned weights back to their warm start (L2-SP, Li et
    al. 2018) by lr * weight of their distance a step, whatever Adam's scaling. The start
    lives in the optimizer state, so checkpoints carry it and a resumed run keeps it."""

    def init(params):
        return StartAnchorState(start_params=jax.tree.map(jnp.array, params))

    def update(updates, state, params=None):
        if params is None:
            raise ValueError("pull_toward_start: the update needs the current params")
        pulled = jax.tree.map(lambda u, p, s: u + weight * (p - s),
                              updates, params, state.start_params)
        return pulled, state

    return optax.GradientTransformation(init, update)


def make_optimizer(settings: float | OptimizerSettings) -> optax.GradientTransformation:
    """Adam as the reference (torch defaults: b1 0.9, b2 0.999, eps 1e-8), or plain SGD,
    on the schedule of `settings`, after global-norm clipping when `clip_grad_norm` > 0,
    and with the pull toward the starting weights of `pull_toward_start` when
    `anchor_weight` > 0.

    A bare float is a constant learning rate with Adam (the reference's optimizer exactly).
    """
    if not isinstance(settings, OptimizerSettings):
        return optax.adam(float(settings))
    if settings.lr_schedule == "constant" and not settings.warmup_steps:
        learning_rate = settings.lr
    else:
        learning_rate = learning_rate_schedule(settings)
    if settings.anchor_weight > 0:
        # optax.adam / optax.sgd with the pull between the scaling and the learning rate.
        scaling = [optax.scale_by_adam()] if settings.optimizer == "adam" else []
        step = optax.chain(*scaling, pull_toward_start(settings.anchor_weight),
                           optax.scale_by_learning_rate(learning_rate))
    elif settings.optimizer == "sgd":
        step = optax.sgd(learning_rate)
    else:
        step = optax.adam(learning_rate)
    if settings.clip_grad_norm > 0:
        return optax.chain(optax.clip_by_global_norm(settings.clip_grad_norm), step)
    return step
