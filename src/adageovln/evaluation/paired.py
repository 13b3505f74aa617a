"""Paired comparison of two evaluations on the same episodes (`adageovln compare A B`).

Two policies run on the same episodes give paired samples: the question is how often, and by how
much, A does better than B on the same episode, not whether two means drawn from different
episodes differ. Per metric, over the episodes both runs finished with a finite value:

- `mean_a`, `mean_b` and `diff` = mean(A − B), in the metric's own units (rates as 0..1);
- a percentile bootstrap interval of `diff` (episodes resampled with replacement, seeded);
- `better_a` / `ties` / `better_b`: on how many episodes each side is better (NE and the oracle
  error: lower is better; the rates: higher), and the exact two-sided sign test over the non-ties.
  For a 0/1 metric (SR, OS) that test is McNemar's exact test.

A source is a run folder of `adageovln eval` (its `episodes.rank*of*.jsonl`, metrics under
`record["metrics"]`) or a `world-rollouts` JSON-lines file (metrics at the top of each record).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from adageovln.errors import ConfigError, DatasetError, DatasetNotFound
from adageovln.evaluation.results import read_records, run_records

# metric -> +1 where higher is better, -1 where lower is better
DIRECTION = {"success": 1, "spl": 1, "oracle_success": 1, "distance_to_goal": -1, "oracle_navigation_error": -1,
             "ndtw": 1, "sdtw": 1}
TIE_TOLERANCE = 1e-9


def load_episode_metrics(source: str | Path) -> dict[str, dict[str, float]]:
    """episode id -> {metric: value} of every finished episode of an eval run folder or a rollouts file."""
    path = Path(source)
    if path.is_dir():
        records = run_records(path)
        if not records:
            raise DatasetNotFound(f"{path}: no episodes.rank*of*.jsonl records; pass the folder of an "
                                  f"`adageovln eval` run or a world-rollouts .jsonl file")
    elif path.is_file():
        records = read_records(path)
    else:
        raise DatasetNotFound(f"{path} does not exist; pass the folder of an `adageovln eval` run or a "
                              f"world-rollouts .jsonl file")
    out: dict[str, dict[str, float]] = {}
    for number, record in enumerate(records, 1):
        if "episode_id" not in record:
            raise DatasetError(f"{path}: record {number} has no episode_id; is this an episode record file?")
        episode = str(record["episode_id"])
        if episode in out:
            raise DatasetError(f"{path}: episode {episode!r} appears twice; compare one run per source")
        values = record.get("metrics", record)
        out[episode] = {k: float(values[k]) for k in DIRECTION if isinstance(values.get(k), (int, float))}
    return out


def sign_test_p(wins: int, losses: int) -> float:
    """Exact two-sided sign test: P(a split at least this uneven | each non-tie is a fair coin)."""
    n = wins + losses
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(max(wins, losses), n + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def bootstrap_interval(diffs: np.ndarray, resamples: int, confidence: float, seed: int) -> tuple[float, float]:
    """Percentile bootstrap interval of mean(`diffs` `[N]`): `resamples` resamplings of the N episodes."""
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    chunk = max(1, 2**20 // max(1, diffs.size))
    for start in range(0, resamples, chunk):
        rows = min(chunk, resamples - start)
        means[start:start + rows] = diffs[rng.integers(0, diffs.size, size=(rows, diffs.size))].mean(axis=1)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    return float(low), float(high)


def compare(a: dict[str, dict[str, float]], b: dict[str, dict[str, float]], metrics: tuple[str, ...] | None = None,
            resamples: int = 10000, confidence: float = 0.95, seed: int = 0) -> dict[str, Any]:
    """The paired comparison of A and B (outputs of `load_episode_metrics`) on their common episodes."""
    metrics = tuple(metrics or DIRECTION)
    unknown = [m for m in metrics if m not in DIRECTION]
    if unknown:
        raise ConfigError(f"--metrics: {unknown} cannot be compared; choose from {list(DIRECTION)}")
    if resamples < 1 or not 0.0 < confidence < 1.0:
        raise ConfigError(f"need resamples >= 1 and 0 < confidence < 1, got {resamples} and {confidence}")
    common = sorted(set(a) & set(b))
    if not common:
        raise DatasetError("the two sources share no episode id; compare runs of the same split and episodes "
                           "(the same --num-episodes and --episode-selection)")
    rows = []
    for metric in metrics:
        pairs = [(a[e].get(metric, math.nan), b[e].get(metric, math.nan)) for e in common]
        finite = np.array([(x, y) for x, y in pairs if math.isfinite(x) and math.isfinite(y)], dtype=float)
        row: dict[str, Any] = {"metric": metric, "episodes": len(finite), "non_finite": len(pairs) - len(finite)}
        if len(finite) == 0:
            rows.append(row | dict.fromkeys(("mean_a", "mean_b", "diff", "ci_low", "ci_high")) |
                        {"better_a": 0, "ties": 0, "better_b": 0, "sign_p": 1.0})
            continue
        diffs = finite[:, 0] - finite[:, 1]
        signed = diffs * DIRECTION[metric]
        better_a, better_b = int((signed > TIE_TOLERANCE).sum()), int((signed < -TIE_TOLERANCE).sum())
        low, high = bootstrap_interval(diffs, resamples, confidence, seed)
        rows.append(row | {"mean_a": float(finite[:, 0].mean()), "mean_b": float(finite[:, 1].mean()),
                           "diff": float(diffs.mean()), "ci_low": low, "ci_high": high, "better_a": better_a,
                           "ties": len(diffs) - better_a - better_b, "better_b": better_b,
                           "sign_p": sign_test_p(better_a, better_b)})
    return {"episodes": len(common), "only_a": len(set(a) - set(b)), "only_b": len(set(b) - set(a)),
            "resamples": resamples, "confidence": confidence, "seed": seed, "metrics": rows}


def format_comparison(result: dict[str, Any], name_a: str = "A", name_b: str = "B") -> str:
    """A plain-text table of `compare`'s result, rates in percent and NE in metres."""
    from adageovln.evaluation.tables import METRIC_COLUMNS

    columns = {key: (title, scale, decimals) for key, title, scale, decimals in METRIC_COLUMNS}
    columns["oracle_navigation_error"] = ("oracle NE", 1.0, 2)
    level = round(100 * result["confidence"])
    header = ["metric", name_a, name_b, f"{name_a} - {name_b}", f"{level}% interval",
              f"{name_a} better / tie / {name_b} better",
              "sign p", "n"]
    body = []
    for r in result["metrics"]:
        title, scale, decimals = columns[r["metric"]]
        if r["diff"] is None:
            body.append([title, "n/a", "n/a", "n/a", "n/a", "0 / 0 / 0", "n/a", "0"])
            continue
        shown = {k: f"{r[k] * scale:.{decimals}f}" for k in ("mean_a", "mean_b", "diff", "ci_low", "ci_high")}
        body.append([title, shown["mean_a"], shown["mean_b"], shown["diff"],
                     f"[{shown['ci_low']}, {shown['ci_high']}]", f"{r['better_a']} / {r['ties']} / {r['better_b']}",
                     f"{r['sign_p']:.3g}", str(r["episodes"])])
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip() for row in [header, *body]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    notes = [f"{result['episodes']} common episodes (only in {name_a}: {result['only_a']}, only in {name_b}: "
             f"{result['only_b']}); rates in %, NE in m; interval: percentile bootstrap of the mean difference, "
             f"{result['resamples']} resamples, seed {result['seed']}; sign p: exact two-sided sign test over "
             f"the episodes that are not ties"]
    skipped = [f"{r['metric']}: {r['non_finite']}" for r in result["metrics"] if r["non_finite"]]
    if skipped:
        notes.append("pairs left out for a non-finite value: " + ", ".join(skipped))
    return "\n".join(lines + [""] + notes)
