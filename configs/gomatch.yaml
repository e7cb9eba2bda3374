# The GoMatch baseline (dvl-tum/gomatch, GoMatchBVs) as a configuration of the same code.
# Used by: python -m a2gnn_jax.convert SRC.ckpt DST --arch gomatch
feature_dim: 128
encoder_blocks: 12
classifier_blocks: 4
layers: [self, cross, self]
num_neighbors: 10
num_groups: 1
num_heads: 4
use_maxpool_branch: true
use_annular_branch: false
use_angle_embedding: false
use_color_encoder: false
classifier_input: features
sinkhorn_iters: 20
sinkhorn_eps: 0.1
bin_score_init: 1.0
mutual_fallback_max: 4
match_threshold: 0.5
loss_log_eps: 0.0
