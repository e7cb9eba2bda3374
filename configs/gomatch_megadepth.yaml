# python train.py --config configs/gomatch_megadepth.yaml --workdir runs/gomatch_megadepth --set data.root=/path/to/data_root
# The GoMatch baseline (dvl-tum/gomatch, GoMatchBVs) trained as its authors did, which is
# the protocol A2-GNN kept, on the released MegaDepth files (GoMatch / DGC-GNN layout;
# data_root holds MegaDepth_undistort/, see docs/data_format.md; splits in
# configs/datasets.yml: 99 train, 16 val scenes): Adam lr 1e-3, batch 16, 50 epochs,
# outlier rate exactly 0.5, 100..1024 points per side, top-1 database image, GT threshold
# 0.001, classifier labels at rpthres 0.01, best checkpoint by validation loss.
# train.steps = 50 epochs x (training queries / 16); with about 49.5k training queries
# (up to 500 per scene) that is about 155k steps: set it to 50 * len / 16 of your copy.
# data.root (relative: to the current directory) is the base of the sources' relative
# roots, so one --set data.root=DIR moves both; a list index sets one source alone:
# --set data.val.0.root=DIR (absolute, or relative to data.root). datasets_yml is
# relative to the current directory (run from the repo root).
# Training pads to 512 or 1024 points per side: at most 4 (N, M) shapes, each compiling
# the train step once (samples are equally large on both sides, so usually 2).
model: gomatch
data:
  root: data
  train:
    - {kind: released, root: ".", dataset: megadepth, datasets_yml: configs/datasets.yml,
       split: train, keypoints: SIFT1024}
  val:
    - {kind: released, root: ".", dataset: megadepth, datasets_yml: configs/datasets.yml,
       split: val, keypoints: SIFT1024}
  topk: 1
  npts: [100, 1024]
  outlier_rate: [0.5, 0.5]
  val_npts: [10, 1024]
  val_outlier_rate: [0.0, 1.0]
  inls2d_thres: 0.001
  buckets: [512, 1024]
  val_buckets: [256, 512, 1024]
train:
  steps: 155000
  batch_size: 16
  lr: 1.0e-3
  seed: 93
  rpthres: 0.01
  log_every: 50
  eval_every: 3000           # about one epoch, as the reference validates
  best_metric: val_loss
  best_mode: min
