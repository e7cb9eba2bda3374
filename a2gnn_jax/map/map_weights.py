"""The weights fine-tuned for one map (`map finetune`): where they live, and their key.

MAP/finetuned holds parameters and model.yaml as `orbax_io.save_params` writes them; its
`extra.json` names the sha256 of the map file they were trained on, so weights of an
earlier version of a map (rebuilt since) are never used for the new one. `localize --map
MAP` takes them when no `--checkpoint` is given (`checkpoint_for_map`).
"""
from __future__ import annotations

import hashlib
import json
import pathlib
from typing import Optional

from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.map import mapfile

WEIGHTS_DIR = "finetuned"


def map_digest(map_path: str | pathlib.Path) -> str:
    """The sha256 of the map file (a map folder or its map.npz)."""
    digest = hashlib.sha256()
    with open(mapfile.resolve_path(pathlib.Path(map_path)), "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def finetuned_weights(map_path: str | pathlib.Path) -> tuple[Optional[pathlib.Path], str]:
    """The map's fine-tuned weights folder when there is one keyed to its map file, and a
    note for the user ("" when there is nothing to say).

    `map_path`: a map folder or its map file; anything else (a COLMAP model, a prepared
    dataset) has none.
    """
    map_path = pathlib.Path(map_path)
    folder = map_path if map_path.is_dir() else map_path.parent
    weights = folder / WEIGHTS_DIR
    if not (folder / mapfile.FILE_NAME).is_file() or not weights.is_dir():
        return None, ""
    try:
        extra = json.loads((weights / orbax_io.EXTRA_FILE).read_text())
    except (OSError, ValueError) as error:
        return None, f"warning: {weights}: unreadable ({error}); not used"
    if not isinstance(extra, dict) or extra.get("map_sha256") != map_digest(folder):
        return None, (f"warning: {weights} was fine-tuned on another version of "
                      f"{folder / mapfile.FILE_NAME} (the map was rebuilt since); not used: "
                      f"run `python -m a2gnn_jax.map finetune {folder} ...` again")
    return weights, ""


def checkpoint_for_map(checkpoint: Optional[pathlib.Path], map_path: pathlib.Path
                       ) -> tuple[pathlib.Path, list[str]]:
    """The weights to localise with, and lines to tell the user: `checkpoint` when given,
    else the map's fine-tuned weights.

    Raises:
      ValueError: no `checkpoint` and the map has no (current) fine-tuned weights.
    """
    weights, note = finetuned_weights(map_path)
    if checkpoint is not None:
        return checkpoint, ([f"note: --checkpoint {checkpoint} given; the map's fine-tuned "
                             f"weights {weights} are not used"] if weights else [])
    if weights is None:
        raise ValueError(
            (note + "; " if note else "") +
            f"--checkpoint is required: --map {map_path} has no fine-tuned weights (give "
            "the weights to localise with, e.g. --checkpoint weights/a2gnn, or fine-tune "
            f"them on the map first: python -m a2gnn_jax.map finetune {map_path} --images "
            "DIR --checkpoint weights/a2gnn)")
    return weights, [f"weights: the map's fine-tuned ones, {weights}"]
