"""Stage-by-stage parity of our network against the reference fixtures.

    python -m a2gnn_jax.parity --checkpoint SRC.ckpt --fixtures DIR [--json OUT]

reads the reference checkpoint (architecture recognised from its keys, model config
`configs/<arch>.yaml` unless `--config`), runs every `case_<n2d>x<n3d>.npz` of DIR as
one unpadded sample with the fixture's Sinkhorn iteration count (the reference stops
early), and compares every stage: descriptors, kNN indices, OT cost / potentials /
scores, mutual mask, match probabilities, loss pieces and, where `grads_<case>.npz`
exists, the gradient of the training loss w.r.t. every parameter. It prints a table
(case x stage: max abs error, error relative to the array's max magnitude) and, as
its last line,

    parity: <n> cases, worst rel error <x> (<case>/<stage>), matches identical: yes|no

Exit status 0 only when, in every case: every descriptor array and `ot_scores` is
within 1e-4 of the array's max magnitude; `knn_idx*`, `mutual_mask` and the -1
pattern of `match_probs` are identical; `match_probs` is within 1e-4 abs; the loss
pieces are within 1e-4 relative; every gradient tensor with a real gradient is
within 1e-3 relative (Frobenius) or has every entry within 1e-6 abs (a floor for
gradients that are small sums of large terms, docs/parity.md), and each round-off one
(biases that a later instance norm cancels, listed by the fixtures' READMEs) within
1e-5 abs. Rows marked
`info` are reported but not judged. Exit status 2: the inputs could not be read.

Known deliberate difference: with batch > 1 the reference tiles samples cyclically
before its encoders, which changes instance-norm statistics; our masked batch equals
the reference at batch 1 for every sample, which is what the fixtures hold.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import re
import sys
import zipfile
from typing import Sequence

import jax
import numpy as np

from a2gnn_jax import cli
from a2gnn_jax.network import losses
from a2gnn_jax.network import model as model_lib
from a2gnn_jax.checkpoints import torch_mapping, torch_reader
from a2gnn_jax.config import ModelConfig, load_model_config
from a2gnn_jax.convert import model_config_path

DESCRIPTOR_REL_TOL = 1e-4
MATCH_PROBS_ABS_TOL = 1e-4
LOSS_REL_TOL = 1e-4
GRAD_REL_TOL = 1e-3
GRAD_ABS_FLOOR = 1e-6   # a real gradient also passes when every entry is this close
GRAD_ROUNDOFF_ABS_TOL = 1e-5
RPTHRES = 0.01        # the fixtures' reprojection threshold of a positive pair
LOSS_PIECES = ("loss", "loss_log", "loss_cls")
# The only biases with a real gradient (both READMEs); every other bias feeds a
# per-channel constant that a later instance norm removes.
REAL_GRADIENT_BIASES = ("attn.proj.0.bias", "classifier.encoder.conv_in.0.bias",
                        "classifier.conv_out.bias")


def is_roundoff_gradient(name: str) -> bool:
    """True for parameters whose gradient is mathematically zero (compare abs only)."""
    return name.endswith(".bias") and not name.endswith(REAL_GRADIENT_BIASES)


def case_names(fixtures: pathlib.Path) -> list[str]:
    """`<n2d>x<n3d>` of every case file, smallest first."""
    names = [m.group(1) for p in fixtures.glob("case_*.npz")
             if (m := re.fullmatch(r"case_(\d+x\d+)\.npz", p.name))]
    return sorted(names, key=lambda n: math.prod(int(v) for v in n.split("x")))


CASE_KEYS = ("pts2d_bvs", "pts3d_bvs", "color2d", "color3d", "pts3d_world", "R", "t", "K",
             "matches_bin", "sinkhorn_iters")


def read_fixture(path: pathlib.Path, required: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Every array of a fixture `.npz`; a truncated or corrupt file, or a missing key, is
    a ValueError naming the file."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {key: archive[key] for key in archive.files}
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError) as err:
        raise ValueError(f"{path}: unreadable or truncated fixture "
                         f"({type(err).__name__}: {err})") from err
    missing = [key for key in required if key not in arrays]
    if missing:
        raise ValueError(f"{path}: fixture lacks the array(s) {missing}")
    return arrays


def case_batch(case: dict) -> dict[str, np.ndarray]:
    """One unpadded sample of a fixture case as a batch of 1 (shared interface)."""
    n2d, n3d = len(case["pts2d_bvs"]), len(case["pts3d_bvs"])
    return {
        "pts2d": case["pts2d_bvs"][None], "pts3d": case["pts3d_bvs"][None],
        "color2d": case["color2d"][None], "color3d": case["color3d"][None],
        "mask2d": np.ones((1, n2d), bool), "mask3d": np.ones((1, n3d), bool),
        "pts3d_world": case["pts3d_world"][None], "R": case["R"][None], "t": case["t"][None],
        "K": case["K"][None], "matches_bin": case["matches_bin"][None],
        "sample_valid": np.ones((1,), bool),
    }


def _array_row(stage, ours, ref, rule, tol=None):
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    if ours.shape != ref.shape:
        return {"stage": stage, "rule": rule, "max_abs": math.inf, "rel": math.inf, "ok": False,
                "note": f"shape {ours.shape} vs reference {ref.shape}"}
    max_abs = float(np.max(np.abs(ours - ref))) if ref.size else 0.0
    scale = float(np.max(np.abs(ref))) if ref.size else 0.0
    rel = max_abs / scale if scale > 0 else (0.0 if max_abs == 0 else math.inf)
    if rule == "rel":
        ok = rel <= tol
    elif rule == "abs":
        ok = max_abs <= tol
    else:
        ok = True
    return {"stage": stage, "rule": rule, "tol": tol, "max_abs": max_abs, "rel": rel, "ok": bool(ok)}


def _identical_row(stage, ours, ref, note=""):
    ours, ref = np.asarray(ours), np.asarray(ref)
    same = ours.shape == ref.shape and bool(np.array_equal(ours, ref))
    mismatches = int(np.sum(ours != ref)) if ours.shape == ref.shape else -1
    return {"stage": stage, "rule": "identical", "max_abs": 0.0 if same else math.nan,
            "rel": 0.0 if same else math.nan, "ok": same,
            "note": note or ("" if same else f"{mismatches} entries differ")}


def _knn_row(stage, ours, ref):
    """Our k columns hold the reference's min(k, n - 1) columns, then -1 at invalid slots."""
    width = ref.shape[1]
    same = ours.shape[0] == ref.shape[0] and ours.shape[1] >= width \
        and bool(np.array_equal(ours[:, :width], ref)) and bool(np.all(ours[:, width:] == -1))
    return {"stage": stage, "rule": "identical", "max_abs": 0.0 if same else math.nan,
            "rel": 0.0 if same else math.nan, "ok": same,
            "note": "" if same else f"neighbour indices differ (ours {ours.shape}, reference {ref.shape})"}


def compare_case(outputs: dict, pieces: dict, case: dict) -> list[dict]:
    """Rows of one case (forward stages and loss pieces)."""
    rows = []
    desc_keys = [k for k in case if re.fullmatch(r"desc(2d|3d)_\w+|self\d+_x\d_(2d|3d)", k)]
    for key in desc_keys:
        # desc2d_final / desc3d_final are our outputs desc2d / desc3d.
        ours = outputs[key[:6]] if key.endswith("_final") else outputs[key]
        rows.append(_array_row(key, ours[0], case[key], "rel", DESCRIPTOR_REL_TOL))
    for side in ("2d", "3d"):
        rows.append(_knn_row(f"knn_idx{side}", np.asarray(outputs[f"knn_idx{side}"][0]),
                             case[f"knn_idx{side}"]))
    rows.append(_array_row("ot_cost", outputs["ot_cost"][0], case["ot_cost"], "info"))
    rows.append(_array_row("ot_u", outputs["u"][0], case["ot_u"], "info"))
    rows.append(_array_row("ot_v", outputs["v"][0], case["ot_v"], "info"))
    rows.append(_array_row("ot_scores", outputs["scores"][0], case["ot_scores"], "rel",
                           DESCRIPTOR_REL_TOL))
    rows.append(_identical_row("mutual_mask", outputs["mutual_mask"][0], case["mutual_mask"]))
    ours_probs = np.asarray(outputs["match_probs"][0])
    rows.append(_identical_row("match_probs_pattern", ours_probs == -1, case["match_probs"] == -1))
    rows.append(_array_row("match_probs", ours_probs, case["match_probs"], "abs",
                           MATCH_PROBS_ABS_TOL))
    for name in LOSS_PIECES:
        ours, ref = float(np.asarray(pieces[name])[0]), float(case[name])
        diff = abs(ours - ref)
        rel = diff / abs(ref) if ref != 0 else (0.0 if diff == 0 else math.inf)
        rows.append({"stage": name, "rule": "rel", "tol": LOSS_REL_TOL, "max_abs": diff,
                     "rel": rel, "ok": bool(rel <= LOSS_REL_TOL)})
    return rows


def compare_gradients(ours: dict, ref: dict) -> tuple[list[dict], dict]:
    """Summary rows (real / round-off) and per-tensor results."""
    per_tensor = {}
    missing = sorted(set(ref) - set(ours)) + sorted(set(ours) - set(ref))
    for name in sorted(set(ref) & set(ours)):
        g, r = np.asarray(ours[name], np.float64), np.asarray(ref[name], np.float64)
        if is_roundoff_gradient(name):
            max_abs = float(np.max(np.abs(g - r)))
            per_tensor[name] = {"kind": "roundoff", "max_abs": max_abs,
                                "ok": bool(max_abs <= GRAD_ROUNDOFF_ABS_TOL)}
        else:
            ref_norm = float(np.linalg.norm(r))
            rel = float(np.linalg.norm(g - r)) / ref_norm if ref_norm > 0 else math.inf
            max_abs = float(np.max(np.abs(g - r))) if g.size else 0.0
            per_tensor[name] = {"kind": "real", "rel_frobenius": rel, "max_abs": max_abs,
                                "ok": bool(rel <= GRAD_REL_TOL or max_abs <= GRAD_ABS_FLOOR)}
    real = {k: v for k, v in per_tensor.items() if v["kind"] == "real"}
    roundoff = {k: v for k, v in per_tensor.items() if v["kind"] == "roundoff"}
    worst_real = max(real, key=lambda k: real[k]["rel_frobenius"]) if real else None
    worst_round = max(roundoff, key=lambda k: roundoff[k]["max_abs"]) if roundoff else None
    rows = [
        {"stage": f"grads_real[{len(real)}]", "rule": "rel_fro", "tol": GRAD_REL_TOL,
         "max_abs": max((v["max_abs"] for v in real.values()), default=0.0),
         "rel": real[worst_real]["rel_frobenius"] if worst_real else 0.0,
         "ok": bool(all(v["ok"] for v in real.values())), "note": worst_real or ""},
        {"stage": f"grads_roundoff[{len(roundoff)}]", "rule": "abs", "tol": GRAD_ROUNDOFF_ABS_TOL,
         "max_abs": roundoff[worst_round]["max_abs"] if worst_round else 0.0,
         "rel": math.nan, "ok": bool(all(v["ok"] for v in roundoff.values())),
         "note": worst_round or ""},
    ]
    if missing:
        rows.append({"stage": "grads_keys", "rule": "identical", "max_abs": math.nan,
                     "rel": math.nan, "ok": False, "note": f"keys differ: {missing}"})
    return rows, per_tensor


def make_functions(config: ModelConfig):
    """Jitted forward(+loss) and loss-gradient functions of (params, batch, iters)."""
    net = model_lib.A2GNN(config)

    def forward_and_loss(params, batch, iters):
        outputs = net.apply({"params": params}, batch, iters=iters, return_intermediates=True)
        loss, pieces = losses.total_loss(outputs, batch, RPTHRES, config.loss_log_eps)
        return loss, (pieces, outputs)

    forward = jax.jit(forward_and_loss, static_argnums=2)
    gradient = jax.jit(jax.value_and_grad(forward_and_loss, has_aux=True), static_argnums=2)
    return forward, gradient


def run_parity(checkpoint: pathlib.Path, fixtures: pathlib.Path, config: ModelConfig | None = None,
               cases: Sequence[str] | None = None) -> dict:
    """Runs every (or the named) case; returns the JSON-able report."""
    state_dict = torch_reader.read_state_dict(checkpoint)
    architecture = torch_mapping.detect_architecture(state_dict)
    if config is None:
        config = load_model_config(model_config_path(architecture))
    params = torch_mapping.state_dict_to_params(state_dict, config)
    available = case_names(fixtures)
    if not available:
        raise FileNotFoundError(f"{fixtures}: no case_<n2d>x<n3d>.npz files")
    names = list(cases) if cases else available
    unknown = sorted(set(names) - set(available))
    if unknown:
        raise FileNotFoundError(f"{fixtures}: no case file for {unknown}; have {available}")
    forward, gradient = make_functions(config)
    report = {"checkpoint": str(checkpoint), "fixtures": str(fixtures),
              "architecture": architecture, "cases": {}}
    for name in names:
        case = read_fixture(fixtures / f"case_{name}.npz", CASE_KEYS)
        batch = case_batch(case)
        iters = int(case["sinkhorn_iters"])
        grads_path = fixtures / f"grads_{name}.npz"
        per_tensor = {}
        if grads_path.exists():
            (_, (pieces, outputs)), grads = gradient(params, batch, iters)
            grad_sd = torch_mapping.params_to_state_dict(jax.device_get(grads), config,
                                                         include_aliases=False)
            grad_rows, per_tensor = compare_gradients(grad_sd, read_fixture(grads_path))
        else:
            _, (pieces, outputs) = forward(params, batch, iters)
            grad_rows = []
        outputs, pieces = jax.device_get(outputs), jax.device_get(pieces)
        rows = compare_case(outputs, pieces, case) + grad_rows
        report["cases"][name] = {"sinkhorn_iters": iters, "rows": rows, "gradients": per_tensor,
                                 "ok": all(r["ok"] for r in rows)}
    return summarise(report)


def summarise(report: dict) -> dict:
    worst = (0.0, "", "")
    identical = True
    for name, result in report["cases"].items():
        for row in result["rows"]:
            if row["rule"] in ("rel", "abs", "rel_fro") and not math.isnan(row["rel"]) \
                    and row["rel"] >= worst[0]:
                worst = (row["rel"], name, row["stage"])
            if row["rule"] == "identical" and not row["ok"]:
                identical = False
    report["worst"] = {"rel": worst[0], "case": worst[1], "stage": worst[2]}
    report["matches_identical"] = identical
    report["ok"] = all(result["ok"] for result in report["cases"].values())
    return report


def format_report(report: dict) -> str:
    lines = [f"architecture {report['architecture']}: {report['checkpoint']}",
             f"{'case':<10} {'stage':<22} {'max abs':>11} {'rel':>11} {'rule':>9} {'tol':>8}  status"]
    for name, result in report["cases"].items():
        for row in result["rows"]:
            tol = f"{row['tol']:.0e}" if row.get("tol") else ""
            status = "info" if row["rule"] == "info" else ("ok" if row["ok"] else "FAIL")
            note = f"  {row['note']}" if row.get("note") else ""
            lines.append(f"{name:<10} {row['stage']:<22} {row['max_abs']:>11.3e} {row['rel']:>11.3e} "
                         f"{row['rule']:>9} {tol:>8}  {status}{note}")
    worst = report["worst"]
    lines.append(f"parity: {len(report['cases'])} cases, worst rel error {worst['rel']:.3e} "
                 f"({worst['case']}/{worst['stage']}), matches identical: "
                 f"{'yes' if report['matches_identical'] else 'no'}")
    return "\n".join(lines)


@cli.tool
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m a2gnn_jax.parity", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, type=pathlib.Path, help="reference .ckpt")
    parser.add_argument("--fixtures", required=True, type=pathlib.Path,
                        help="directory with case_*.npz (and grads_*.npz)")
    parser.add_argument("--json", type=pathlib.Path, help="write the full report here")
    parser.add_argument("--config", type=pathlib.Path,
                        help="model YAML instead of configs/<architecture>.yaml")
    parser.add_argument("--cases", help="comma-separated subset, e.g. 10x12,37x45")
    args = parser.parse_args(argv)
    cases = [c.strip() for c in args.cases.split(",")] if args.cases else None
    config = load_model_config(args.config) if args.config else None
    report = run_parity(args.checkpoint, args.fixtures, config, cases)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1, default=float))
    print(format_report(report))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
