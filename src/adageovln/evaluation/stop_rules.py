"""Score the Agent's STOP rules exactly from one evaluation run in which the agent never stopped.

A STOP rule decides only when to answer STOP; until it does, the agent answers the best of the
other actions, which is what the never-stopping agent (`eval --stop-threshold inf`) does at every
call. So every rule walks the never-stopping walk up to the first call at which it stops, and one
such run scores every rule on the same episodes exactly. Its records hold per call `p_stop`
(P(STOP) over the actions' first tokens) and `stop_won` (STOP's first token tops the others: the
argmax answers STOP), beside `agent_call_steps` and the walk.

A rule is (`min_forward` N, `threshold` t): STOP at the first call after at least N MOVE_FORWARD
actions (the Agent's `stop_after_forward`; 0: from the first call) at which the argmax answers
STOP (t None) or P(STOP) >= t (`stop_threshold`). The episode of a rule is the never-stopping
record cut there: the actions before that call and a STOP, the positions up to it (the STOP adds
the same position once more, as the env records it). A rule that never fires keeps the whole
record: the walk of the never-stopping run, a failure at the step limit. A never-stopping run
with a shorter limit than VLN-CE's 500 steps (`eval --max-steps 200`: such walks are the costly
part) scores every rule that fires within it exactly; one that has not fired by then is counted
`capped` and as a failure there, so SR is then a lower bound by at most the capped share.

- `stop_call(record, min_forward, threshold)` → the call index at which the rule stops, or None.
- `rule_metrics(record, min_forward, threshold)` → the episode's metrics (`envs.measures.
  episode_metrics`, without DTW: the gt file is not read), whether it stopped and whether it was
  `capped`.
- `score_rules(records, min_forwards, thresholds)` → one row per rule: SR with its Wilson interval,
  OS, NE, oracle NE, SPL, mean steps, how many stopped, and against the plain argmax on the same
  episodes the successes gained and lost with their sign-test p.
- `never_stopping_records(run_dir)`: the records of such a run, or one clear error.

Tune a rule on one split (val_seen, or training paths), report it on another.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from adageovln.constants import MAX_STEPS, MOVE_FORWARD
from adageovln.errors import DatasetError

DEFAULT_MIN_FORWARDS = (0, 4, 8, 12, 16, 20, 24, 28, 32, 40, 48)


def never_stopping_records(run_dir: str | Path) -> list[dict[str, Any]]:
    """The finished episode records of an `eval --stop-threshold inf` run folder."""
    from adageovln.evaluation.config import EvalConfig
    from adageovln.evaluation.results import run_records

    run = Path(run_dir)
    config_file = run / "config.json"
    if not config_file.is_file():
        raise DatasetError(f"{run}: no config.json; pass the folder of an `adageovln eval --stop-threshold inf` run")
    config = EvalConfig.load(config_file)
    if config.stop_threshold != math.inf or config.stop_after_forward:
        raise DatasetError(f"{run} ran with stop_threshold={config.stop_threshold}, stop_after_forward="
                           f"{config.stop_after_forward}: STOP rules are scored from a run whose agent never stopped "
                           "(`adageovln eval ... --stop-threshold inf`)")
    records = run_records(run)
    if not records:
        raise DatasetError(f"{run} holds no finished episodes yet")
    for r in records:
        if "p_stop" not in r or "stop_won" not in r:
            raise DatasetError(f"{run}: episode {r.get('episode_id')!r} has no per-call p_stop / stop_won (recorded "
                               "before they were); rerun the evaluation with this version")
    return records


def stop_call(record: dict[str, Any], min_forward: int = 0, threshold: float | None = None) -> int | None:
    """Index of the first call at which the rule (`min_forward`, `threshold`) answers STOP, or None."""
    actions, steps = record["actions"], record["agent_call_steps"]
    forwards, seen = 0, 0
    for call, step in enumerate(steps):
        forwards += sum(a == MOVE_FORWARD for a in actions[seen:step])
        seen = step
        if forwards < min_forward:
            continue
        fires = record["stop_won"][call] if threshold is None else record["p_stop"][call] >= threshold
        if fires:
            return call
    return None


def rule_metrics(record: dict[str, Any], min_forward: int = 0, threshold: float | None = None) -> dict[str, float]:
    """The episode of the rule, cut from the never-stopping `record`: its metrics (success, oracle
    success, NE, oracle NE, SPL, path length, steps), `stopped` (0/1) and `capped` (1: the rule did
    not fire within a run shorter than VLN-CE's `MAX_STEPS`, whose episode would go on)."""
    from adageovln.envs.measures import episode_metrics

    call = stop_call(record, min_forward, threshold)
    positions = record["positions"]
    distances = [math.inf if d is None else float(d) for d in record["distance_to_goal"]]
    if call is None:
        out = episode_metrics(positions, distances, bool(record["stop"]), with_dtw=False)
    else:
        step = record["agent_call_steps"][call]
        out = episode_metrics([*positions[: step + 1], positions[step]], [*distances[: step + 1], distances[step]],
                              True, with_dtw=False)
    capped = call is None and record["steps"] < MAX_STEPS
    return {**out, "stopped": float(call is not None), "capped": float(capped)}


def score_rules(records: list[dict[str, Any]], min_forwards=DEFAULT_MIN_FORWARDS,
                thresholds: tuple[float | None, ...] = (None,)) -> list[dict[str, Any]]:
    """One row per (min_forward, threshold): SR (percent, Wilson 95%), OS, NE, oracle NE, SPL,
    mean steps, episodes that stopped, episodes `capped` (see `rule_metrics`), and the successes
    `gained` / `lost` against the plain argmax (min_forward 0) with their sign-test p. `threshold`
    None is the argmax."""
    from adageovln.evaluation.metrics import wilson_interval
    from adageovln.evaluation.paired import sign_test_p

    if not records:
        raise ValueError("score_rules needs at least one never-stopping episode record")
    rows = []
    n = len(records)
    argmax = [rule_metrics(r)["success"] for r in records]
    for threshold in thresholds:
        for min_forward in min_forwards:
            if min_forward < 0:
                raise ValueError(f"score_rules: min_forward must be >= 0, got {min_forward}")
            episodes = [rule_metrics(r, min_forward, threshold) for r in records]
            successes = int(sum(e["success"] for e in episodes))
            gained = sum(e["success"] > a for e, a in zip(episodes, argmax, strict=True))
            lost = sum(e["success"] < a for e, a in zip(episodes, argmax, strict=True))
            low, high = wilson_interval(successes, n)
            finite = [e["distance_to_goal"] for e in episodes if math.isfinite(e["distance_to_goal"])]
            rows.append({
                "min_forward": min_forward, "threshold": threshold, "episodes": n, "successes": successes,
                "SR": 100.0 * successes / n, "SR_low": 100.0 * low, "SR_high": 100.0 * high,
                "OS": 100.0 * sum(e["oracle_success"] for e in episodes) / n,
                "NE": sum(finite) / len(finite) if finite else None,
                "oracle_NE": sum(e["oracle_navigation_error"] for e in episodes) / n,
                "SPL": 100.0 * sum(e["spl"] for e in episodes) / n,
                "steps": sum(e["steps"] for e in episodes) / n,
                "stopped": int(sum(e["stopped"] for e in episodes)),
                "capped": int(sum(e["capped"] for e in episodes)),
                "gained": gained, "lost": lost, "sign_p": sign_test_p(gained, lost),
            })
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| no STOP before N forward moves | rule | SR (Wilson 95%) | OS | NE | oracle NE | SPL | steps | stopped | capped "
             "| vs argmax: gained / lost (sign p) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        rule = "argmax" if r["threshold"] is None else f"P(STOP) >= {r['threshold']:g}"
        ne = "n/a" if r["NE"] is None else f"{r['NE']:.2f}"
        lines.append(f"| {r['min_forward']} | {rule} | {r['SR']:.1f} ({r['SR_low']:.1f}-{r['SR_high']:.1f}) | "
                     f"{r['OS']:.1f} | {ne} | {r['oracle_NE']:.2f} | {r['SPL']:.1f} | {r['steps']:.1f} | "
                     f"{r['stopped']}/{r['episodes']} | {r['capped']} | {r['gained']} / {r['lost']} ({r['sign_p']:.3f}) |")
    return "\n".join(lines)

