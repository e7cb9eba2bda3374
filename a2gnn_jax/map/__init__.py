"""Maps made from plain photos and kept without descriptors.

- `build`: SfM with pycolmap (SIFT, matching, incremental mapping) from a folder of photos;
- `mapfile`: the descriptor-free map file (`map.npz`) and its reader;
- `database`: the database images a query is matched against, from a map file, a COLMAP
  model or a prepared dataset (`localize`'s map);
- `finetune`: the matcher fine-tuned on the map's own photos (`map finetune`);
- `python -m a2gnn_jax.map build | export | finetune | view`: the commands (`__main__`).
"""
