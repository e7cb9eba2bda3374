"""Training curves: `python -m a2gnn_jax.plot WORKDIR [--out FILE]`.

Reads `WORKDIR/metrics.jsonl` (one JSON object per line, at least `step` and `loss`)
and draws every numeric series against the step, training rows and validation rows
(`val_*` keys) in separate panels. A resumed run may have logged a step twice; the last
row for a step wins.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

from a2gnn_jax import cli


def read_metrics(path: pathlib.Path) -> list[dict]:
    """Rows of a metrics.jsonl file, de-duplicated by step (last row wins per key).

    An unterminated last line (a run appending right now, or killed during an append)
    is left out.
    """
    by_step: dict[int, dict] = {}
    text = path.read_text()
    lines = text.splitlines()
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            if number == len(lines) and not text.endswith("\n"):
                break
            raise ValueError(f"{path}:{number}: not a JSON object: {err}") from err
        if "step" not in row:
            raise ValueError(f"{path}:{number}: row has no 'step'")
        by_step.setdefault(int(row["step"]), {}).update(row)
    return [by_step[step] for step in sorted(by_step)]


def series(rows: list[dict], key: str) -> tuple[list[int], list[float]]:
    steps, values = [], []
    for row in rows:
        value = row.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            steps.append(int(row["step"]))
            values.append(float(value))
    return steps, values


def plot_curves(workdir: pathlib.Path, out: pathlib.Path | None = None) -> pathlib.Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(workdir / "metrics.jsonl")
    keys = sorted({k for row in rows for k, v in row.items()
                   if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool)})
    train_keys = [k for k in keys if not k.startswith("val_") and k in
                  ("loss", "loss_m", "loss_or", "cls_precision", "cls_recall", "steps_per_s")]
    val_keys = [k for k in keys if k.startswith("val_")]
    panels = [("training", [k for k in train_keys if k.startswith("loss")]),
              ("classifier (train)", [k for k in train_keys if k.startswith("cls_")]),
              ("validation losses", [k for k in val_keys if "loss" in k]),
              ("validation reprojection AUC (%)", [k for k in val_keys if "auc" in k]),
              ("validation classifier", [k for k in val_keys if "cls_" in k]),
              ("validation median errors (deg / units)",
               [k for k in val_keys if k.endswith("_err_q50")])]
    panels = [(title, ks) for title, ks in panels if ks]
    fig, axes = plt.subplots(1, max(len(panels), 1), figsize=(5 * max(len(panels), 1), 4),
                             squeeze=False)
    for ax, (title, ks) in zip(axes[0], panels):
        for key in ks:
            ax.plot(*series(rows, key), label=key, marker="." if key.startswith("val_") else None)
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(str(workdir.name))
    fig.tight_layout()
    out = out or workdir / "curves.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


@cli.tool
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workdir", type=pathlib.Path)
    parser.add_argument("--out", type=pathlib.Path, default=None,
                        help="image to write (default WORKDIR/curves.png)")
    args = parser.parse_args(argv)
    if not (args.workdir / "metrics.jsonl").exists():
        print(f"error: {args.workdir / 'metrics.jsonl'} not found", file=sys.stderr)
        return 2
    print(plot_curves(args.workdir, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
