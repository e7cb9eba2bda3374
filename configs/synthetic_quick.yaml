# python train.py --config configs/synthetic_quick.yaml --workdir runs/synthetic_quick
# Learns visibly in about 10 minutes on a 2-core CPU (1-1.8 steps/s on a shared machine;
# one run, steps 100 -> 300: val loss 8.76 -> 8.45, val classifier precision 0.21 -> 0.31,
# AUC@5px 31 -> 40; train loss_m 7.3 -> 6.9 from step 10): synthetic scenes with at most 256
# keypoints per image, batch 4, one pad size (256), so the train step compiles once.
# The network is the released A2-GNN configuration (add --set model=gomatch for GoMatch).
model: a2gnn
data:
  train:
    - kind: synthetic
      num_samples: 480        # 16 scenes x 30 queries
      seed: 0
      scene: {max_keypoints: 256, sfm_features: 1024}
  val:
    - kind: synthetic
      num_samples: 16
      seed: 1
      scene: {max_keypoints: 256, sfm_features: 1024}
  topk: 1
  npts: [64, 256]
  outlier_rate: [0.5, 0.5]
  val_npts: [10, 256]
  val_outlier_rate: [0.0, 1.0]
  inls2d_thres: 0.001
  buckets: [256]
  val_buckets: [256]
train:
  steps: 500
  batch_size: 4
  val_batch_size: 8
  lr: 1.0e-3
  rpthres: 0.01
  log_every: 10
  eval_every: 100
