"""Data parallelism: a 1-D `data` mesh over the devices, the batch split along its first
axis over it (`shard_batch`), the state replicated (`replicate`)."""
from __future__ import annotations

from typing import Any, Iterable, Mapping, Optional

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"
# What the jitted steps read of a padded batch (the rest stays on the host).
DEVICE_KEYS = ("pts2d", "color2d", "mask2d", "pts3d", "color3d", "mask3d", "pts3d_world",
               "R", "t", "matches_bin", "sample_valid")


def data_mesh(devices: Optional[Iterable] = None) -> Mesh:
    """A 1-D mesh (axis `data`) over `devices` (default: every device of every process,
    process by process, so that each process's devices hold one block of the batch)."""
    if devices is None:
        devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    return Mesh(np.asarray(list(devices)), (DATA_AXIS,))


def process_share(mesh: Mesh) -> tuple[int, int]:
    """(share, num_shares): which consecutive block of the batch axis this process's
    devices hold, out of how many equal blocks."""
    devices = list(mesh.devices.flat)
    mine = [position for position, device in enumerate(devices)
            if device.process_index == jax.process_index()]
    if not mine or mine != list(range(mine[0], mine[0] + len(mine))) or \
            len(devices) % len(mine) or mine[0] % len(mine):
        raise ValueError(f"data mesh: this process's devices sit at positions {mine} of "
                         f"{len(devices)}; expected one aligned consecutive block")
    return mine[0] // len(mine), len(devices) // len(mine)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def shard_batch(batch: Mapping[str, np.ndarray], mesh: Mesh,
                keys: Iterable[str] = DEVICE_KEYS, *, process_local: bool = False) -> dict:
    """Global arrays split along the batch axis over the mesh.

    process_local=False: `batch` is the whole global batch (every process holds it) and
    each process contributes the slices its own devices hold. True: `batch` is this
    process's block only (`process_share`; the training pipeline's share), assembled
    with the other processes' blocks into the global array.
    """
    sharding = batch_sharding(mesh)
    num_shares = process_share(mesh)[1] if process_local else 1
    out = {}
    for key in keys:
        array = np.asarray(batch[key])
        global_shape = (array.shape[0] * num_shares,) + array.shape[1:]
        if global_shape[0] % mesh.size:
            raise ValueError(f"batch of {global_shape[0]} samples cannot be split over "
                             f"{mesh.size} devices; choose a batch size divisible by it")
        if process_local:
            out[key] = jax.make_array_from_process_local_data(sharding, array, global_shape)
        else:
            out[key] = jax.make_array_from_callback(array.shape, sharding,
                                                    lambda index, a=array: a[index])
    return out


def replicate(tree: Any, mesh: Mesh) -> Any:
    return jax.device_put(tree, replicated(mesh))
