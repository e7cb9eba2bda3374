"""The weights fine-tuned for one map (`map finetune`): where they live, and their key.

MAP/finetuned holds parameters and model.yaml as `orbax_io.save_params` writes them; its
`extra.json` names the sha256 of the map file they were trained on, so weights of an
earlier version of a map (rebuilt since) are never used for the new one, and the
checkpoint they started from. `localize --map MAP` takes them when no `--checkpoint` is
given (`checkpoint_for_map`), with their start weights as its fallback for the photos
the fine-tuned weights cannot localise (`fallback_for_map`).
"""
from __future__ import annotations

import hashlib
import json
import pathlib
from typing import Optional

from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.map import mapfile

WEIGHTS_DIR = "finetuned"
# A relative start checkpoint is looked for from the working directory, then from the
# repository holding the package (where `weights/a2gnn` lives in a source checkout).
REPOSITORY_ROOT = pathlib.Path(__file__).resolve().parents[2]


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


def start_weights(weights: pathlib.Path) -> tuple[Optional[pathlib.Path], str]:
    """The checkpoint fine-tuned weights started from (their `extra.json`'s
    `start_checkpoint`), when it is still there, and a note for the user ("" when found)."""
    try:
        recorded = json.loads((weights / orbax_io.EXTRA_FILE).read_text()).get(
            "start_checkpoint")
    except (OSError, ValueError, AttributeError) as error:
        return None, f"{weights}: no readable start checkpoint ({error})"
    if not recorded:
        return None, f"{weights / orbax_io.EXTRA_FILE} names no start_checkpoint"
    path = pathlib.Path(recorded)
    for candidate in (path, REPOSITORY_ROOT / path) if not path.is_absolute() else (path,):
        if candidate.exists():
            return candidate, ""
    return None, f"the start checkpoint {recorded} (from {weights / orbax_io.EXTRA_FILE}) " \
                 f"is not found"


def fallback_for_map(fallback: Optional[pathlib.Path], use_start: bool,
                     checkpoint: Optional[pathlib.Path], map_path: pathlib.Path
                     ) -> tuple[Optional[pathlib.Path], list[str]]:
    """The weights `localize` falls back on for a photo whose pose the first weights
    cannot give (`inference.solve.takes_fallback`), and lines to tell the user.

    `fallback` when given; else, when the map's fine-tuned weights are used (no
    `checkpoint`) and `use_start`, the weights they started from (`start_weights`; none,
    with a note, when they are not found); else none.
    """
    if fallback is not None:
        return fallback, [f"fallback weights: {fallback}"]
    if checkpoint is not None or not use_start:
        return None, []
    weights, _ = finetuned_weights(map_path)
    if weights is None:
        return None, []
    start, note = start_weights(weights)
    if start is None:
        return None, [f"note: no fallback weights: {note} (give --fallback-checkpoint)"]
    return start, [f"fallback weights: {start}, the fine-tuned weights' start, for the "
                   f"photos they cannot localise (--no-fallback: none)"]
