# python train.py --config configs/synthetic_ship.yaml --workdir runs/ship_a2gnn --set data.root=data
# python train.py --config configs/synthetic_ship.yaml --workdir runs/ship_gomatch --set data.root=data model=gomatch
# The run that produces the shipped weights: synthetic MegaDepth-like scenes mixed with the
# real fox scene, the same config and budget for A2-GNN and GoMatch (model=gomatch). First
# prepare fox twice (from the repo root, shared material in ../shared):
#   python -m a2gnn_jax.prepare colmap --model ../shared/data/fox/sparse/0 --images ../shared/data/fox/images --out data/fox_all --query-every 1 --split train
#   python -m a2gnn_jax.prepare colmap --model ../shared/data/fox/sparse/0 --images ../shared/data/fox/images --out data/fox_heldout --query-every 8 --split test
# fox_all makes every image a query; training drops the ones --query-every 8 picks, which
# are the queries of fox_heldout and only ever seen in validation.
# Aimed at unseen real scenes, not at fox: most samples are synthetic (240 varied scenes,
# each query drawn afresh every epoch), fox only 15 %; the sampling protocol is the
# paper's (1024 SIFT-like keypoints, outlier rate 0.5, 100..1024 points, top-1), so the
# weights see the point density of the released test data. One pad size (1024): the train
# step compiles once. Validation: held-out synthetic scenes plus the held-out fox queries.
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
    - {kind: synthetic, num_samples: 48, seed: 1}
    - {kind: released, root: fox_heldout, dataset: fox, split: test}
  train_samples: 4000          # samples per epoch of the mix
  topk: 1
  npts: [100, 1024]
  outlier_rate: [0.5, 0.5]
  val_npts: [10, 1024]
  val_outlier_rate: [0.0, 1.0]
  inls2d_thres: 0.001
  buckets: [1024]
  val_buckets: [256, 512, 1024]
train:
  steps: 6000
  batch_size: 8
  lr: 1.0e-3
  seed: 93
  rpthres: 0.01
  log_every: 20
  eval_every: 500
  best_metric: val_loss
  best_mode: min
