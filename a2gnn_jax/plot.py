"""Training curves: `python -m a2gnn_jax.plot WORKDIR [WORKDIR ...] [--out FILE]`.

Reads `WORKDIR/metrics.jsonl` (one JSON object per line, at least `step` and `loss`).
One work directory: every numeric series against the step, training rows and
validation rows (`val_*` keys) in separate panels. Several: the runs side by side, one
line per run in each panel (training loss, validation AUC@1/5/10 px, validation loss,
classifier precision / recall), to compare runs at equal steps. A resumed run may have
logged a step twice; the last row for a step wins.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

from a2gnn_jax import cli, outputs

DEFAULT_NAME = "curves.png"


def image_format(path: pathlib.Path) -> str:
    """The image format matplotlib writes for `path` (its suffix; PNG without one)."""
    return path.suffix.lstrip(".").lower() or "png"


def supported_formats() -> list[str]:
    """The image formats matplotlib writes (`--out`'s suffix must be one)."""
    from matplotlib.backend_bases import FigureCanvasBase   # deferred: matplotlib
    return sorted(FigureCanvasBase.get_supported_filetypes())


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
    out = out or workdir / DEFAULT_NAME
    outputs.write_file_atomically(out, lambda path: fig.savefig(path, dpi=110,
                                                                format=image_format(out)))
    plt.close(fig)
    return out


COMPARED_PANELS = (
    ("training loss (mean of 10 logged rows)", ("loss",)),
    ("validation AUC@5px (%)", ("val_auc_5px",)),
    ("validation AUC@1 / @10px (%)", ("val_auc_1px", "val_auc_10px")),
    ("validation loss", ("val_loss",)),
    ("validation classifier precision / recall", ("val_cls_precision", "val_cls_recall")),
)


def _running_mean(values: list[float], width: int) -> list[float]:
    return [sum(values[max(0, i - width + 1):i + 1]) / len(values[max(0, i - width + 1):i + 1])
            for i in range(len(values))]


def plot_comparison(workdirs: list[pathlib.Path], out: pathlib.Path) -> pathlib.Path:
    """The runs of `workdirs` side by side, one line per run and key (see the module doc)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [(workdir.name, read_metrics(workdir / "metrics.jsonl")) for workdir in workdirs]
    columns = 3
    rows_of_panels = -(-len(COMPARED_PANELS) // columns)
    fig, axes = plt.subplots(rows_of_panels, columns, figsize=(5 * columns, 4 * rows_of_panels),
                             squeeze=False)
    for ax in axes.flat[len(COMPARED_PANELS):]:
        ax.set_visible(False)
    styles = ("-", "--", ":", "-.")
    for ax, (title, keys) in zip(axes.flat, COMPARED_PANELS):
        for color, (name, rows) in enumerate(runs):
            for style, key in zip(styles, keys):
                steps, values = series(rows, key)
                if not steps:
                    continue
                if key == "loss":
                    values = _running_mean(values, 10)
                label = name if len(keys) == 1 else f"{name} {key.removeprefix('val_')}"
                ax.plot(steps, values, style, color=f"C{color}", label=label,
                        marker="." if key.startswith("val_") else None)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    outputs.write_file_atomically(out, lambda path: fig.savefig(path, dpi=110,
                                                                format=image_format(out)))
    plt.close(fig)
    return out


@cli.tool
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workdirs", type=pathlib.Path, nargs="+", metavar="WORKDIR")
    parser.add_argument("--out", type=pathlib.Path, default=None,
                        help="image to write (default WORKDIR/curves.png for one run; "
                             "required for several)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing image (only an image of the --out "
                             "suffix's format)")
    args = parser.parse_args(argv)
    for workdir in args.workdirs:
        if not (workdir / "metrics.jsonl").exists():
            print(f"error: {workdir / 'metrics.jsonl'} not found", file=sys.stderr)
            return 2
    if len(args.workdirs) > 1 and args.out is None:
        print("error: --out FILE is required when comparing several runs", file=sys.stderr)
        return 2
    out = args.out or args.workdirs[0] / DEFAULT_NAME
    supported = supported_formats()
    if image_format(out) not in supported:
        print(f"error: --out {out}: matplotlib writes no '{image_format(out)}' images; "
              f"expected one of {', '.join(supported)}", file=sys.stderr)
        return 2
    try:
        outputs.check_output_file(out, "plot", flag="--out", overwrite=args.overwrite,
                                  inputs=[("WORKDIR", workdir / "metrics.jsonl")
                                          for workdir in args.workdirs])
    except outputs.OutputRefused as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if len(args.workdirs) == 1:
        print(plot_curves(args.workdirs[0], out))
    else:
        print(plot_comparison(args.workdirs, out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
