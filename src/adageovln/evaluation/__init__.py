"""Evaluation: VLN-CE metrics (metrics.py), the run config (config.py), the sharded resumable runner
(runner.py), run files and merge (results.py), memory probes (probes.py), the built-in world's
evaluation splits (world_data.py), tables, plots, the HTML report, the ablation suites, and the
`eval` / `ablate` / `report` / `merge` subcommands (commands.py)."""
