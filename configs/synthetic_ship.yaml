# python train.py --config configs/synthetic_ship.yaml --workdir runs/ship_a2gnn
# python train.py --config configs/synthetic_ship.yaml --workdir runs/ship_gomatch --set model=gomatch
# The first stage of the shipped weights (2026-12-12): synthetic MegaDepth-like scenes mixed with the
# real fox scene, the same config and budget for A2-GNN and GoMatch (model=gomatch). First
# prepare fox twice (from the repo root, shared material in ../shared):
#   python -m a2gnn_jax.prepare colmap --model ../shared/data/fox/sparse/0 --images ../shared/data/fox/images --out data/fox_all --query-every 1 --split train
#   python -m a2gnn_jax.prepare colmap --model ../shared/data/fox/sparse/0 --images ../shared/data/fox/images --out data/fox_heldout --query-every 8 --split test
# fox_all makes every image a query; training drops the ones --query-every 8 picks, which
# are the queries of fox_heldout and only ever seen in validation. The fox roots are
# relative to data.root (itself relative to the current directory): --set data.root=DIR
# moves both fox sources at once; one source alone: --set data.train.1.root=DIR
# (a list index picks the source, counting from 0).
# Aimed at unseen real scenes, not at fox: most samples are synthetic (240 varied scenes,
# each query drawn afresh every epoch), fox only 15 %; outlier rate 0.5, top-1, as the
# paper. Sized for the CPU budget of that stage (about 1 hour on a shared 2-core
# machine, both models at once): 300 steps of batch 4, each side subsampled to 100..256
# points (scenes keep 1024 SIFT-like keypoints), one pad size (256), so the train step
# compiles once. Validation sees every keypoint (up to 1024): 16 held-out synthetic
# samples plus the held-out fox queries, every 150 steps.
# A longer budget would train as the paper samples: npts [100, 1024] and buckets [1024]
# (the density of the released test data), batch 8-16, several thousand steps (e.g.
# 6000, eval_every 500, 48 synthetic validation samples); a 1024-point batch of 16 needs
# about 12 GB and 1-2 minutes per step on 2 shared cores (docs/benchmarks.md).
model: a2gnn
data:
  root: data
  train:
    - kind: synthetic
      weight: 0.85
      num_samples: 7200       # 240 scenes x 30 queries
      seed: 0
      cache_scenes: 240
    - kind: released
      weight: 0.15
      root: fox_all
      dataset: fox
      split: train
      exclude_query_every: 8
  val:
    - {kind: synthetic, num_samples: 16, seed: 1}
    - {kind: released, root: fox_heldout, dataset: fox, split: test}
  train_samples: 4000          # samples per epoch of the mix
  topk: 1
  npts: [100, 256]
  outlier_rate: [0.5, 0.5]
  val_npts: [10, 1024]
  val_outlier_rate: [0.0, 1.0]
  inls2d_thres: 0.001
  buckets: [256]
  val_buckets: [256, 512, 1024]
train:
  steps: 300
  batch_size: 4
  lr: 1.0e-3
  seed: 93
  rpthres: 0.01
  log_every: 10
  eval_every: 150
  best_metric: val_loss
  best_mode: min
