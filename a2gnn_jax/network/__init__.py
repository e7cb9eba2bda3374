"""The network: A2-GNN (and GoMatch, a configuration of the same code) over padded
batches with masks. Imports run one way: geometry, graph -> layers -> sinkhorn, matching
-> model; losses for training.

- `geometry`: bearing vectors, projection, rolls about the optical axis;
- `graph`: kNN graphs on bearing vectors, their rings and angles;
- `layers`: PointResNet, the self layer's angle-annular and max-pool branches, the
  cross layer, the outlier classifier;
- `sinkhorn`: log-domain optimal transport with a dustbin;
- `matching`: the mutual assignment and its fallback;
- `model`: `A2GNN`, its four stages (encode, attend, transport, reject) and the
  shared-query layout for top-k;
- `losses`: the transport plan's likelihood and the classifier's balanced cross-entropy.
"""
