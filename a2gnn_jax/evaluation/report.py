"""What a benchmark writes: results.json, results.md, the plots, and the output folder.

`write_results` writes results.json (the runs of `run.run_benchmark`), results.md (the
runs as `results_table`, the per-scene medians as `per_scene_table`, the timing method)
and the PNG plots (`plot_recall_curves`, `plot_auc_vs_outlier_rate`) under a folder that
`check_output_dir` refuses to overwrite unless asked; `default_out_dir` names a fresh one.
"""
from __future__ import annotations

import collections
import datetime
import json
import pathlib

import numpy as np

from a2gnn_jax import outputs
from a2gnn_jax.evaluation.run import TIMING_METHOD
from a2gnn_jax.inference.pose import PROTOCOL_RANSAC, RansacSettings

OUTPUT_FILES = ("results.json", "results.md", "recall_curves.png", "auc_vs_outlier_rate.png")


# ----------------------------------------------------------------------------- output folder
TOOL = "evaluate"


def _owned(out_dir: pathlib.Path) -> set[str]:
    """The OUTPUT_FILES of `out_dir` that an evaluation wrote: those its ownership marker
    lists, or (results written before the marker existed) all of them when the folder
    holds nothing else and results.json is one."""
    owned = outputs.owned_entries(out_dir, TOOL)
    if owned or outputs.read_marker(out_dir) is not None:
        return owned
    entries = {path.name for path in out_dir.iterdir()}
    if "results.json" in entries and entries <= set(OUTPUT_FILES):
        return entries
    return set()


def check_output_dir(out_dir, overwrite: bool) -> pathlib.Path:
    """Refuses an output folder that already holds results, unless `overwrite`, and (even
    with it) one whose results.json, results.md or plots an evaluation did not write.

    Other files in the folder are left alone: only OUTPUT_FILES are ever written.
    """
    out_dir = pathlib.Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise outputs.OutputRefused(f"--out {out_dir}: exists and is not a directory; choose "
                                    f"another --out")
    existing = [name for name in OUTPUT_FILES if (out_dir / name).exists()]
    if not existing:
        return out_dir
    owned = _owned(out_dir)
    foreign = [name for name in existing if name not in owned]
    if foreign:
        raise outputs.OutputRefused(
            f"--out {out_dir}: {', '.join(foreign)} was not written by an evaluation (no "
            f"{outputs.MARKER} lists it); --overwrite replaces only an evaluation's own "
            f"files, so choose another --out")
    if not overwrite:
        raise outputs.OutputRefused(f"--out {out_dir}: already holds {existing}; choose another "
                                    f"--out or pass --overwrite")
    return out_dir


# ----------------------------------------------------------------------------- tables, files, plots
def _fmt(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def ransac_label(run: dict) -> str:
    """"colmap 10000" for a run whose PnP-RANSAC is not the protocol's, else "" (results.json
    files from before the setting existed are protocol runs); ", refined" is added when
    the run refined its poses by guided matching (`refinement`)."""
    label = (RansacSettings(**run["ransac"]) if run.get("ransac") else PROTOCOL_RANSAC).describe()
    if run.get("pose_refinement"):
        label = f"{label}, refined" if label else "protocol, refined"
    return label


def rolls_label(run: dict) -> str:
    """"-12/0/12" for a run with query rolls (evaluate.py --query-rolls), else ""."""
    return "/".join(f"{angle:g}" for angle in run.get("query_rolls_deg") or ())


def passes_label(run: dict) -> str:
    """The network's test-time passes when not the one plain pass: "rolls -12/0/12",
    "pruned to 256" (evaluate.py --prune-query), both joined by ", "; else ""."""
    parts = [f"rolls {rolls_label(run)}"] if rolls_label(run) else []
    if run.get("prune_query"):
        parts.append(f"pruned to {run['prune_query']}")
    return ", ".join(parts)


def results_table(results: dict) -> str:
    """The runs as a markdown table (also what the terminal shows)."""
    header = ("| checkpoint | topk | merge | queries | failed | AUC 1/5/10 px | R err q25/50/75 deg "
              "| t err q25/50/75 | recall 5cm5/25cm2/50cm5/1m10 | n2d | n3d | GT "
              "| matches (correct) | ms/query | enc/att/OT/OR ms | PnP (+ refinement) ms |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for run in results["runs"] + results.get("outlier_rate_runs", []):
        stages = run["stages_ms"]
        stage_text = "/".join(_fmt(stages.get(key), 1) for key in
                              ("encoder", "attention", "ot", "outlier_rejection"))
        merge = run["merge"] + (f", orate {run['outlier_rate']:g}"
                                if run.get("outlier_rate") is not None else "")
        merge += (f", from rank {run['retrieval_rank']}"
                  if run.get("retrieval_rank", 1) != 1 else "")
        merge += f", RANSAC {ransac_label(run)}" if ransac_label(run) else ""
        merge += f", {passes_label(run)}" if passes_label(run) else ""
        correct = run.get("mean_correct_matches")
        matches = _fmt(run["mean_matches"], 1) + ("" if correct is None else f" ({correct:.1f})")
        lines.append("| " + " | ".join([
            str(run["checkpoint"]), str(run["topk"]), merge, str(run["n_queries"]),
            str(run["failed"]), "/".join(_fmt(run["auc_px"][k]) for k in ("1", "5", "10")),
            "/".join(_fmt(v, 3) for v in run["rot_err_deg_q"]),
            "/".join(_fmt(v, 4) for v in run["trans_err_q"]),
            "/".join(_fmt(run["recall"][k], 1) for k in run["recall"]),
            _fmt(run["mean_n2d"], 1), _fmt(run["mean_n3d"], 1), _fmt(run["mean_gt_matches"], 1),
            matches, _fmt(run["ms_per_query"], 1), stage_text,
            _fmt(stages.get("pnp_ransac"), 1)
            + (f" + {stages['refinement']:.1f}" if stages.get("refinement") is not None
               else "")]) + " |")
    return "\n".join(lines)


def per_scene_table(results: dict) -> str:
    """Per-scene median rotation / translation errors of every run (the paper's Table 2 form)."""
    lines = ["| checkpoint | topk | scene | queries | failed | median R err deg | median t err |",
             "|---|---|---|---|---|---|---|"]
    for run in results["runs"]:
        for scene, row in run["per_scene"].items():
            lines.append(f"| {run['checkpoint']} | {run['topk']} | {scene} | {row['n_queries']} | "
                         f"{row['failed']} | {_fmt(row['rot_err_deg_median'], 3)} | "
                         f"{_fmt(row['trans_err_median'], 4)} |")
    return "\n".join(lines)


def _write_text_atomically(path: pathlib.Path, text: str) -> None:
    staging = path.with_name(f".{path.name}.tmp")
    staging.write_text(text)
    staging.replace(path)


def write_results(results: dict, out_dir, overwrite: bool = False,
                  plots: bool = True) -> list[pathlib.Path]:
    """results.json, results.md (each replaced atomically) and, with `plots`, the PNG
    plots under `out_dir`; returns the paths."""
    out_dir = check_output_dir(out_dir, overwrite)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "results.json", out_dir / "results.md"]
    if plots:
        paths.append(out_dir / "recall_curves.png")
        if results.get("outlier_rate_runs"):
            paths.append(out_dir / "auc_vs_outlier_rate.png")
    # Recorded first: a run killed on the way leaves files a later --overwrite may replace.
    outputs.record_files(out_dir, TOOL, [path.name for path in paths])
    _write_text_atomically(paths[0], json.dumps(results, indent=1, allow_nan=False))
    _write_text_atomically(paths[1], (
        f"# Evaluation results\n\n{results_table(results)}\n\n## Per scene\n\n"
        f"{per_scene_table(results)}\n\n{TIMING_METHOD}\n"))
    if plots:
        plot_recall_curves(results, out_dir / "recall_curves.png")
        if results.get("outlier_rate_runs"):
            plot_auc_vs_outlier_rate(results, out_dir / "auc_vs_outlier_rate.png")
    return paths


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_recall_curves(results: dict, path, max_error_px: float = 20.0) -> pathlib.Path:
    """Percent of queries with a reprojection error below x, for x up to `max_error_px`."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(6, 4))
    thresholds = np.linspace(0, max_error_px, 401)
    for run in results["runs"]:
        errors = np.array([np.inf if q["reproj_err_px"] is None else q["reproj_err_px"]
                           for q in run["per_query"]] + [np.inf] * len(run["unbuilt_queries"]))
        recall = [100.0 * np.mean(errors < x) if len(errors) else 0.0 for x in thresholds]
        axes.plot(thresholds, recall, label=f"{run['checkpoint']} top{run['topk']} {run['merge']}")
    axes.set_xlabel("reprojection error threshold (px)")
    axes.set_ylabel("queries below threshold (%)")
    axes.set_ylim(0, 100)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=7)
    figure.tight_layout()
    outputs.write_file_atomically(path, lambda staging: figure.savefig(staging, dpi=120))
    plt.close(figure)
    return pathlib.Path(path)


def plot_auc_vs_outlier_rate(results: dict, path) -> pathlib.Path:
    """Reprojection AUC at 1 / 5 / 10 px against the controlled outlier rate, per matcher."""
    plt = _pyplot()
    figure, axes = plt.subplots(1, 3, figsize=(12, 3.6), sharey=True)
    by_matcher = collections.defaultdict(list)
    for run in results["outlier_rate_runs"]:
        by_matcher[run["checkpoint"]].append(run)
    for label, runs in by_matcher.items():
        runs = sorted(runs, key=lambda run: run["outlier_rate"])
        rates = [run["outlier_rate"] for run in runs]
        for axis, key in zip(axes, ("1", "5", "10")):
            axis.plot(rates, [run["auc_px"][key] for run in runs], marker="o", label=label)
    for axis, key in zip(axes, ("1", "5", "10")):
        axis.set_title(f"AUC @ {key} px")
        axis.set_xlabel("outlier rate")
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("AUC (%)")
    axes[0].legend(fontsize=7)
    figure.tight_layout()
    outputs.write_file_atomically(path, lambda staging: figure.savefig(staging, dpi=120))
    plt.close(figure)
    return pathlib.Path(path)


def default_out_dir() -> pathlib.Path:
    return pathlib.Path("outputs") / datetime.datetime.now().strftime("evaluate-%Y%m%d-%H%M%S")
