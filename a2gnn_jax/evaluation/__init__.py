"""The localisation benchmark: a matcher over a dataset, PnP-RANSAC, the reference's metrics.

One module per concern (imports run one way: report -> run -> datasets; matchers and
fallback alone):

- `datasets`: the scenes to evaluate (`Dataset`, `load_released_dataset`, the real scene
  shipped with the package `demo_dataset`, `synthetic_dataset`), the samples of one query (`QueryItem`) and their descriptors;
- `matchers`: `NetworkMatcher`, `OracleMatcher`, `DescriptorMatcher`, the union over
  query rolls and pruned second passes (`match_with_rolls`, `pruning`), the network as
  four stages (`stage_functions`) and `load_checkpoint`;
- `run`: one run as the reference benchmark does it (`RunSettings`, the samples of every
  query, the merge of a query's matches, PnP-RANSAC and the metrics, `evaluate_run`) and
  `run_benchmark`; its docstring states the protocol;
- `fallback`: a checkpoint's runs with a fallback checkpoint (`fallback_run`), the rule
  `localize` applies to a map's fine-tuned weights;
- `report`: results.json / results.md, the tables, the plots and the output folder.

The public names of the five are re-exported here, so `evaluation.NetworkMatcher` and
the like work; private helpers stay in their module (`evaluation.matchers._CompiledByShape`).
A re-export is a second reference: to monkeypatch a name, patch the module that reads
it (`evaluation.run.TIMING_BATCHES`, `evaluation.run.evaluate_run`), not this package.
"""
from a2gnn_jax.evaluation.datasets import (Dataset, QueryItem, demo_dataset, demo_path,
                                           load_released_dataset, synthetic_dataset)
from a2gnn_jax.evaluation.matchers import (DESCRIPTOR_FALLBACK_MAX, DescriptorMatcher,
                                           NetworkMatcher, OracleMatcher, load_checkpoint,
                                           match_with_rolls, stage_functions)
from a2gnn_jax.evaluation.run import (EVAL_SEED, TIMING_BATCHES, TIMING_METHOD, RunSettings,
                                      evaluate_run, iter_queries, matched_batches,
                                      merge_query_matches, run_benchmark, score_query)
from a2gnn_jax.evaluation.fallback import fallback_label, fallback_run
from a2gnn_jax.evaluation.report import (OUTPUT_FILES, check_output_dir, default_out_dir,
                                         per_scene_table, plot_auc_vs_outlier_rate,
                                         plot_recall_curves, results_table, write_results)

__all__ = [
    # datasets
    "Dataset", "QueryItem", "demo_dataset", "demo_path", "load_released_dataset",
    "synthetic_dataset",
    # matchers
    "DESCRIPTOR_FALLBACK_MAX", "DescriptorMatcher", "NetworkMatcher", "OracleMatcher",
    "load_checkpoint", "match_with_rolls", "stage_functions",
    # run
    "EVAL_SEED", "TIMING_BATCHES", "TIMING_METHOD", "RunSettings", "evaluate_run",
    "iter_queries", "matched_batches", "merge_query_matches", "run_benchmark", "score_query",
    # fallback
    "fallback_label", "fallback_run",
    # report
    "OUTPUT_FILES", "check_output_dir", "default_out_dir", "per_scene_table",
    "plot_auc_vs_outlier_rate", "plot_recall_curves", "results_table", "write_results",
]
