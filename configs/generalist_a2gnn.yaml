# python train.py --config configs/generalist_a2gnn.yaml --workdir runs/generalist_a2gnn
# The generalist's recipe: the shipped weights' last stage (configs/real_a2gnn.yaml) with
# three more kinds of scene among the real training samples: an internet photo collection
# (reichstag: 74 photos, one camera each, 140-200 3D points an image), a street seen from a
# driving car (kitti_street) and a room filmed with a handheld camera (redkitchen).
# Warm-started from the shipped weights (parameters only: a fresh Adam state and schedule)
# at a third of their rate. Prepare the scenes first (from the repo root):
#   for s in statue kitchen monstree kermit s06 reichstag kitti_street redkitchen; do python -m a2gnn_jax.prepare colmap --model ../shared/data/$s/sparse/0 --images ../shared/data/$s/images --out data/${s}_train --query-every 1 --split train; done
#   for s in sceaux_castle british_museum; do python -m a2gnn_jax.prepare colmap --model ../shared/data/$s/sparse/0 --images ../shared/data/$s/images --out data/${s}_val --query-every 1 --split test; done
#   python -m a2gnn_jax.prepare colmap --model ../shared/data/fox/sparse/0 --images ../shared/data/fox/images --out data/fox_all --query-every 1 --split train
#   python -m a2gnn_jax.prepare colmap --model ../shared/data/fox/sparse/0 --images ../shared/data/fox/images --out data/fox_heldout --query-every 8 --split test
# Validation (checkpoint choice): sceaux_castle, british_museum and fox's held-out photos,
# as for the shipped weights, so the two runs' validation figures compare. Scenes no
# sample of either run comes from and that chose nothing (the held-out test): cyprus_arch
# (ruins), freiburg_office and llff_fern (indoors, forward-facing), palm_desert_drone
# (aerial: a kind wholly out of training). See configs/real_a2gnn.yaml for why each of the
# other settings is what it is.
# Measured (docs/training.md, "What the measurements say about the gap"): on those four
# scenes as good as the shipped weights and no better, so it is not what weights/a2gnn holds.
model: a2gnn
data:
  root: data
  train:
    - {kind: synthetic, weight: 30, num_samples: 1600, seed: 0, cache_scenes: 100}
    - {kind: released, weight: 5, root: statue_train, dataset: statue, npts: [16, 256]}
    - {kind: released, weight: 8, root: kitchen_train, dataset: kitchen, npts: [16, 256]}
    - {kind: released, weight: 8, root: monstree_train, dataset: monstree, npts: [16, 256]}
    - {kind: released, weight: 5, root: kermit_train, dataset: kermit, npts: [16, 256]}
    - {kind: released, weight: 5, root: s06_train, dataset: s06, npts: [16, 256]}
    - {kind: released, weight: 9, root: fox_all, dataset: fox, exclude_query_every: 8, npts: [16, 256]}
    - {kind: released, weight: 3, root: statue_train, dataset: statue, topk: 1, random_topk: true, npts: [16, 256]}
    - {kind: released, weight: 4, root: kitchen_train, dataset: kitchen, topk: 1, random_topk: true, npts: [16, 256]}
    - {kind: released, weight: 4, root: monstree_train, dataset: monstree, topk: 1, random_topk: true, npts: [16, 256]}
    - {kind: released, weight: 2, root: kermit_train, dataset: kermit, topk: 1, random_topk: true, npts: [16, 256]}
    - {kind: released, weight: 2, root: s06_train, dataset: s06, topk: 1, random_topk: true, npts: [16, 256]}
    - {kind: released, weight: 5, root: fox_all, dataset: fox, exclude_query_every: 8, topk: 1, random_topk: true, npts: [16, 256]}
    - {kind: released, weight: 10, root: reichstag_train, dataset: reichstag, npts: [16, 256]}
    - {kind: released, weight: 5, root: kitti_street_train, dataset: kitti_street, npts: [16, 256]}
    - {kind: released, weight: 7, root: redkitchen_train, dataset: redkitchen, npts: [16, 256]}
    - {kind: released, weight: 5, root: reichstag_train, dataset: reichstag, topk: 1, random_topk: true, npts: [16, 256]}
    - {kind: released, weight: 2, root: kitti_street_train, dataset: kitti_street, topk: 1, random_topk: true, npts: [16, 256]}
    - {kind: released, weight: 3, root: redkitchen_train, dataset: redkitchen, topk: 1, random_topk: true, npts: [16, 256]}
  # Each validation query is matched against its 1st, 2nd and 3rd retrieved image apart
  # (retrieval_rank; the entries of one scene pool under its name): 90 (query, image)
  # pairs instead of 30, one pair moving a scene by ~3 points where one query moved it by
  # ~10. A query's pairs mostly pass or fail together, so they smooth the swings between
  # checkpoints more than the choice of queries (bootstrap over the queries: standard
  # error of the mean over scenes 5.8 against 6.5; docs/results.md, "Over retrieval ranks 1-3").
  # evaluate.py's protocol figures are the rank-1 entries alone.
  val:
    - {kind: released, root: sceaux_castle_val, dataset: sceaux_castle, split: test}
    - {kind: released, root: british_museum_val, dataset: british_museum, split: test}
    - {kind: released, root: fox_heldout, dataset: fox, split: test}
    - {kind: released, root: sceaux_castle_val, dataset: sceaux_castle, split: test, retrieval_rank: 2, name: sceaux_castle}
    - {kind: released, root: british_museum_val, dataset: british_museum, split: test, retrieval_rank: 2, name: british_museum}
    - {kind: released, root: fox_heldout, dataset: fox, split: test, retrieval_rank: 2, name: fox}
    - {kind: released, root: sceaux_castle_val, dataset: sceaux_castle, split: test, retrieval_rank: 3, name: sceaux_castle}
    - {kind: released, root: british_museum_val, dataset: british_museum, split: test, retrieval_rank: 3, name: british_museum}
    - {kind: released, root: fox_heldout, dataset: fox, split: test, retrieval_rank: 3, name: fox}
  train_samples: 4000
  topk: 1
  npts: [100, 256]
  # Each side keeps its own outlier rate, clamped to 0.5..0.9 (see the header).
  outlier_rate: [0.5, 0.9]
  val_npts: [10, 1024]
  val_outlier_rate: [0.0, 1.0]
  inls2d_thres: 0.001
  # Query colours changed as internet photos change them (data/augment.py; measured on
  # british_museum: per-photo log brightness 0.18, channel gain spread 0.05).
  color_jitter: {probability: 0.75, brightness: 0.35, contrast: 0.2, gamma: 0.2, channel_gain: 0.05, noise: 0.03}
  buckets: [256]
  val_buckets: [256, 512, 1024]
train:
  steps: 1500
  batch_size: 4
  lr: 3.0e-4
  lr_schedule: warmup_cosine
  warmup_steps: 50
  decay_steps: 1500
  final_lr_fraction: 0.05
  clip_grad_norm: 5.0
  seed: 95
  rpthres: 0.01
  log_every: 10
  eval_every: 250
  best_metric: val_scene_mean_auc_5px
  # Validation poses from COLMAP's LO-RANSAC (10000 trials, as localize and hloc): the
  # protocol's 1000 AP3P trials find a pose from 5-10 % inlier matches only by luck, which
  # made checkpoints' AUCs jump by whole queries (docs/results.md, "The pose solver").
  validation_ransac: {method: colmap, iterations: 10000, confidence: 0.9999}
  best_mode: max
  init_from: weights/a2gnn
