# The released A2-GNN network (3DV 2025). Used by: python -m a2gnn_jax.convert SRC.ckpt DST --arch a2gnn
feature_dim: 128
encoder_blocks: 12
classifier_blocks: 4
layers: [self, cross, self]
num_neighbors: 9
num_groups: 3
num_heads: 4
use_maxpool_branch: true
use_annular_branch: true
use_angle_embedding: true
use_color_encoder: true
classifier_input: bearing_vectors
sinkhorn_iters: 20
sinkhorn_eps: 0.1
bin_score_init: 1.0
mutual_fallback_max: 12
match_threshold: 0.5
loss_log_eps: 1.0e-6
