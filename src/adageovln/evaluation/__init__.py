"""Evaluation: the one episode loop and its actors (rollouts.py), the built-in world's rollouts
(world_eval.py), the run config (config.py), the sharded resumable runner (runner.py), run files
and merge (results.py), VLN-CE metric aggregation (metrics.py), memory probes (memory_probes.py),
the built-in world's evaluation splits (world_data.py), the stop sweep, the served-vs-in-process
replay, tables, plots, the HTML report, paired comparisons and the ablation suites."""
