#!/usr/bin/env bash
# On a machine with a CUDA GPU (after `pip install -e '.[cuda]'`): the float32 parity
# with the reference (A2-GNN and GoMatch), the inference bench (float32 and bfloat16,
# batch 1 and 16, top-1 and top-10, 1024 points), the training-step bench, and a few
# training steps on configs/synthetic_quick.yaml; prints the figures.
#
#   scripts/gpu_check.sh [--cpu] [--out DIR]
#
# --cpu: a dry run of the same commands on the CPU at toy sizes (one parity case, 64
# points, batch 1 and 2, top-1 and top-2, a tiny network for 2 training steps) that checks
# the script itself; tests/test_gpu_check.py runs it. The fixtures come from
# $A2GNN_SHARED (default ../shared). Outputs (JSON, the training work directory) go to
# --out (default: a new temporary folder).
set -euo pipefail
cd "$(dirname "$0")/.."
cpu=0
out=""
while [ $# -gt 0 ]; do
  case "$1" in
    --cpu) cpu=1; shift ;;
    --out) out="$2"; shift 2 ;;
    *) echo "gpu_check.sh: unknown argument $1 (expected --cpu, --out DIR)" >&2; exit 2 ;;
  esac
done
shared="${A2GNN_SHARED:-../shared}"
out="${out:-$(mktemp -d -t a2gnn_gpu_check.XXXXXX)}"
mkdir -p "$out"
python="${PYTHON:-python}"

if [ "$cpu" -eq 1 ]; then
  export JAX_PLATFORMS=cpu
  parity_cases=(--cases 10x12)
  bench_sizes=(--sizes 64 --batch 1 2 --topk 1 2 --runs 1 --warmup 0 --no-stages)
  train_bench=(--sizes 64 --batch 2 --runs 1 --warmup 0 --no-stages)
  training=(--set train.steps=2 train.batch_size=2 train.val_batch_size=2 train.eval_every=2
            train.log_every=1 "data.npts=[32,64]" "data.buckets=[64]" "data.val_npts=[10,64]"
            "data.val_buckets=[64]"
            "model={base: a2gnn, feature_dim: 16, encoder_blocks: 1, classifier_blocks: 1}")
else
  parity_cases=()
  bench_sizes=(--sizes 1024 --batch 1 16 --topk 1 10)
  train_bench=(--sizes 1024 --batch 16)
  training=(--set train.steps=50 train.eval_every=50 train.log_every=10)
  "$python" -c "import jax, sys; backend = jax.default_backend(); print('devices:', jax.devices()); sys.exit(0 if backend == 'gpu' else 'gpu_check.sh: JAX sees no GPU (backend ' + backend + '); install with pip install -e \'.[cuda]\', or pass --cpu for a dry run')"
fi

echo "== parity (float32) =="
"$python" -m a2gnn_jax.parity --checkpoint "$shared/parity/reference.ckpt" \
  --fixtures "$shared/parity" "${parity_cases[@]}" --json "$out/parity_a2gnn.json"
"$python" -m a2gnn_jax.parity --checkpoint "$shared/parity_gomatch/reference.ckpt" \
  --fixtures "$shared/parity_gomatch" "${parity_cases[@]}" --json "$out/parity_gomatch.json"

echo "== inference bench (float32, bfloat16) =="
"$python" -m a2gnn_jax.bench "${bench_sizes[@]}" --precision float32 bfloat16 \
  --json "$out/bench.json"

echo "== training-step bench (float32, bfloat16) =="
"$python" -m a2gnn_jax.bench --train "${train_bench[@]}" --precision float32 bfloat16 \
  --json "$out/bench_train.json"

echo "== training: a few steps =="
"$python" train.py --config configs/synthetic_quick.yaml --workdir "$out/train" --no-progress \
  "${training[@]}"
"$python" - "$out/train/metrics.jsonl" <<'PY'
import json, sys
rows = [json.loads(line) for line in open(sys.argv[1]) if line.strip()]
last = rows[-1]
print(f"training: {last['step']} steps, last loss {last['loss']:.4f}, "
      f"{last['steps_per_s']:.2f} steps/s, val_loss {last.get('val_loss')}")
PY
echo "gpu_check: done; outputs in $out"
