"""orbax_io: exact round trips, refusal to overwrite, incomplete directories, retention."""
from __future__ import annotations

import shutil

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import optax
import pytest
from flax.training import train_state

from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import ModelConfig

CONFIG = ModelConfig(num_neighbors=10, num_groups=1, layers=("self", "cross"),
                     use_annular_branch=False, classifier_input="features", loss_log_eps=0.0)


def small_params(seed: int, as_jax: bool):
    rng = np.random.default_rng(seed)
    tree = {
        "encoder": {"conv_in": {"kernel": rng.normal(size=(2, 8)).astype(np.float32),
                                "bias": rng.normal(size=(8,)).astype(np.float32)}},
        "bin_score": np.float32(rng.normal()).reshape(()),
        "half": rng.normal(size=(3,)).astype(ml_dtypes.bfloat16),
        "counts": rng.integers(-5, 5, size=(2, 2)).astype(np.int32),
        "flags": rng.random(4) > 0.5,
    }
    return jax.tree.map(jnp.asarray, tree) if as_jax else tree


def assert_trees_identical(actual, expected):
    assert jax.tree.structure(actual) == jax.tree.structure(expected)
    for a, e in zip(jax.tree.leaves(actual), jax.tree.leaves(expected)):
        a, e = np.asarray(a), np.asarray(e)
        assert (a.dtype, a.shape) == (e.dtype, e.shape)
        assert a.tobytes() == e.tobytes()


@pytest.mark.parametrize("as_jax", [False, True], ids=["numpy", "jax"])
def test_params_round_trip(tmp_path, as_jax):
    params = small_params(0, as_jax)
    extra = {"source": "reference.ckpt", "hyper_parameters": {"lr": 0.001, "npts": [100, 1024]}}

    written = orbax_io.save_params(tmp_path / "ckpt", params, CONFIG, extra)
    restored, config, restored_extra = orbax_io.restore_params(tmp_path / "ckpt")

    assert written == (tmp_path / "ckpt").absolute()
    assert_trees_identical(restored, params)
    assert config == CONFIG
    assert restored_extra == extra
    assert orbax_io.is_params_checkpoint(tmp_path / "ckpt")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]      # no staging left


def test_exported_params_name_no_machine_path(tmp_path):
    """Shipped weights are committed and copied: no file may hold the folder they were
    written in (orbax's commit marker names it)."""
    target = orbax_io.save_params(tmp_path / "ckpt", small_params(4, False), CONFIG)
    files = [path for path in target.rglob("*") if path.is_file()]
    assert any(path.name == "commit_success.txt" for path in files)
    for path in files:
        assert str(tmp_path).encode() not in path.read_bytes(), path


def test_refuses_to_overwrite_unless_asked(tmp_path):
    target = tmp_path / "ckpt"
    first, second = small_params(1, False), small_params(2, False)
    orbax_io.save_params(target, first, CONFIG, {"n": 1})

    with pytest.raises(FileExistsError, match="not empty; pass overwrite=True"):
        orbax_io.save_params(target, second, CONFIG, {"n": 2})
    assert_trees_identical(orbax_io.restore_params(target)[0], first)

    orbax_io.save_params(target, second, ModelConfig(), {"n": 2}, overwrite=True)
    params, config, extra = orbax_io.restore_params(target)
    assert_trees_identical(params, second)
    assert (config, extra) == (ModelConfig(), {"n": 2})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


def test_empty_existing_directory_is_used(tmp_path):
    (tmp_path / "ckpt").mkdir()
    orbax_io.save_params(tmp_path / "ckpt", small_params(3, False), CONFIG)
    assert orbax_io.restore_params(tmp_path / "ckpt")[2] == {}


def test_failed_save_leaves_nothing_behind(tmp_path):
    with pytest.raises(TypeError, match="extra must be JSON-serialisable"):
        orbax_io.save_params(tmp_path / "a", small_params(0, False), CONFIG, {"x": object()})
    with pytest.raises(TypeError, match=r"params\['w'\]\['b'\] is a str, not an array or number"):
        orbax_io.save_params(tmp_path / "b", {"w": {"a": np.ones(2), "b": "x"}}, CONFIG)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("removed", [orbax_io.MODEL_FILE, orbax_io.PARAMS_DIR, orbax_io.EXTRA_FILE])
def test_restore_of_incomplete_directory(tmp_path, removed):
    target = tmp_path / "ckpt"
    orbax_io.save_params(target, small_params(0, False), CONFIG)
    victim = target / removed
    if victim.is_dir():
        shutil.rmtree(victim)
    else:
        victim.unlink()

    with pytest.raises(FileNotFoundError, match=f"missing \\['{removed}'\\]"):
        orbax_io.restore_params(target)


def test_restore_of_damaged_parameters(tmp_path):
    target = tmp_path / "ckpt"
    orbax_io.save_params(target, small_params(0, False), CONFIG)
    (target / orbax_io.PARAMS_DIR / "_METADATA").unlink()

    with pytest.raises(ValueError, match="params: cannot restore the parameters"):
        orbax_io.restore_params(target)


def test_restore_of_absent_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such checkpoint directory"):
        orbax_io.restore_params(tmp_path / "nothing")


# --------------------------------------------------------------------- training checkpoints

def make_state(scale: float):
    params = {"dense": {"kernel": jnp.full((3, 2), scale, jnp.float32),
                        "bias": jnp.arange(2, dtype=jnp.float32) * scale}}
    state = train_state.TrainState.create(apply_fn=None, params=params, tx=optax.adam(1e-3))
    grads = jax.tree.map(jnp.ones_like, params)
    return state.apply_gradients(grads=grads)       # non-trivial Adam moments


@pytest.mark.parametrize("async_save", [True, False])
def test_train_state_round_trip_and_resume(tmp_path, async_save):
    state = make_state(2.5)
    data_state = {"epoch": 3, "position": 17, "seed": 7, "order": [4, 1, 3]}
    with orbax_io.make_checkpoint_manager(tmp_path / "run", async_save=async_save) as manager:
        assert orbax_io.restore_latest(manager, make_state(0.0)) is None
        assert orbax_io.save_train_state(manager, 10, state, data_state, {"loss": 0.5})

    # A new process: a fresh manager on the same directory.
    with orbax_io.make_checkpoint_manager(tmp_path / "run") as manager:
        step, restored, restored_data = orbax_io.restore_latest(manager, make_state(0.0))
    assert step == 10
    assert restored_data == data_state
    assert_trees_identical(restored.params, state.params)
    assert_trees_identical(restored.opt_state, state.opt_state)
    assert int(restored.step) == int(state.step)


@pytest.mark.parametrize("best_mode,losses,kept,best", [
    ("min", [3.0, 1.0, 2.0, 5.0], [2, 4], 2),
    ("max", [3.0, 1.0, 2.0, 0.5], [1, 4], 1),
])
def test_keeps_best_and_latest(tmp_path, best_mode, losses, kept, best):
    with orbax_io.make_checkpoint_manager(tmp_path / "run", keep_best_metric="val/loss",
                                          best_mode=best_mode, max_to_keep=1) as manager:
        for step, loss in enumerate(losses, start=1):
            orbax_io.save_train_state(manager, step, make_state(step), {"step": step},
                                      {"val/loss": np.float32(loss), "other": 1.0})
        manager.wait_until_finished()
        assert manager.all_steps() == kept
        assert manager.best_step() == best
        restored, _ = orbax_io.restore_step(manager, best, make_state(0.0))
    assert_trees_identical(restored.params, make_state(best).params)


def test_without_metric_keeps_latest_n(tmp_path):
    with orbax_io.make_checkpoint_manager(tmp_path / "run", max_to_keep=2) as manager:
        for step in range(1, 5):
            orbax_io.save_train_state(manager, step, make_state(step), {})
        manager.wait_until_finished()
        assert manager.all_steps() == [3, 4]


def test_missing_ranking_metric_and_bad_data_state(tmp_path):
    with orbax_io.make_checkpoint_manager(tmp_path / "run", keep_best_metric="val/loss") as manager:
        with pytest.raises(KeyError, match="lack 'val/loss'"):
            orbax_io.save_train_state(manager, 1, make_state(1.0), {}, {"loss": 1.0})
        with pytest.raises(TypeError, match="data_state must be JSON-serialisable"):
            orbax_io.save_train_state(manager, 1, make_state(1.0), {"rng": np.zeros(2)},
                                      {"val/loss": 1.0})
        with pytest.raises(FileNotFoundError, match="no checkpoint for step 5"):
            orbax_io.restore_step(manager, 5, make_state(0.0))
        assert manager.all_steps() == []
