"""A run folder's files, reading them back, and the summary (what `adageovln merge` writes).

Run folder:
  config.json                    the EvalConfig (strict), with its hash in summary.json
  plan.json                      every episode id of the run in evaluation order, and the world size
  episodes.rank{r}of{w}.jsonl    one JSON object per finished episode, appended as it ends
  rank{r}of{w}.done              written by a rank that finished its share
  views/{episode_id}/            frame thumbnails of the episodes kept for the report
  episodes.jsonl, summary.json   written by `merge_run` (records in plan order, and the summary)

An episode record: episode_id, scene_id, instruction, rank, metrics (adageovln.envs.measures
keys), steps, stop, forced_stop, positions [[x, y, z]] (T + 1), headings (T + 1), actions (T),
distance_to_goal (T + 1, None = unreachable), per agent call kv_bytes and latency_s {gfm,
retention, vlm}, per env step latency_s.env, memory {gfm_kv | probe: {mean, peak, samples}} in bytes,
wall_s, and `view` for the report episodes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from adageovln.data.jsonl import read_jsonl
from adageovln.errors import RunNotFound
from adageovln.evaluation.metrics import aggregate, rate_intervals
from adageovln.evaluation.outcomes import (
    outcome_counts,
    route_room_progress,
    start_room_exits,
    stop_turns,
    stopped_short_progress,
)

MB = 10**6
LATENCY_PARTS = ("gfm", "retention", "vlm", "env")


def rank_file(run_dir: str | Path, rank: int, world: int) -> Path:
    return Path(run_dir) / f"episodes.rank{rank}of{world}.jsonl"


def done_file(run_dir: str | Path, rank: int, world: int) -> Path:
    return Path(run_dir) / f"rank{rank}of{world}.done"


def append_record(path: Path, record: dict[str, Any]) -> None:
    """Append one record as a line and flush it to disk, so a kill loses at most the line in flight."""
    line = json.dumps(record, separators=(",", ":"), allow_nan=True) + "\n"
    with open(path, "a", encoding="utf-8") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def read_records(path: Path) -> list[dict[str, Any]]:
    """Records of one JSON-lines file (`read_jsonl`: a truncated last line is dropped, a broken
    line anywhere else is an error naming the file and line)."""
    return [record for _, record in read_jsonl(path)]


def repair_tail(path: Path) -> None:
    """Cut a truncated last line off a rank file before appending to it again."""
    if not path.exists():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        path.write_bytes(data[: data.rfind(b"\n") + 1])


def run_records(run_dir: str | Path) -> list[dict[str, Any]]:
    """Every finished episode of a run, from every rank file (any world size), one per episode id."""
    out: dict[str, dict[str, Any]] = {}
    for path in sorted(Path(run_dir).glob("episodes.rank*of*.jsonl")):
        for record in read_records(path):
            out.setdefault(str(record["episode_id"]), record)
    return list(out.values())


def _weighted(blocks: list[dict[str, float]]) -> dict[str, float] | None:
    """Step-weighted mean and max peak of per-episode {mean, peak, samples} blocks."""
    blocks = [b for b in blocks if b and b.get("samples")]
    if not blocks:
        return None
    n = sum(b["samples"] for b in blocks)
    return {"mean": sum(b["mean"] * b["samples"] for b in blocks) / n, "peak": max(b["peak"] for b in blocks), "samples": n}


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Metric means (finite values only, non-finite counted), memory in MB and latency in ms.

    rate_intervals: the Wilson 95% interval of SR and OS (`metrics.rate_intervals`).

    memory: {"gfm_kv_mb": {mean, peak}, probe_mb: {mean, peak}} — means over every agent step of
    every episode, peaks over the whole run. latency_ms: per-step mean of each component.
    """
    metrics = aggregate([r["metrics"] for r in records])
    memory: dict[str, Any] = {}
    kv = _weighted([_block(r["kv_bytes"]) for r in records])
    if kv is not None:
        memory["gfm_kv_mb"] = {"mean": kv["mean"] / MB, "peak": kv["peak"] / MB}
    probes = sorted({name for r in records for name in r.get("memory", {})} - {"gfm_kv"})  # kv: from kv_bytes
    for name in probes:
        block = _weighted([r["memory"].get(name) for r in records])
        if block is not None:
            memory[f"{name}_mb"] = {"mean": block["mean"] / MB, "peak": block["peak"] / MB}
    latency = {}
    for part in LATENCY_PARTS:
        values = [v for r in records for v in r["latency_s"].get(part, [])]
        if values:
            latency[part] = 1000.0 * sum(values) / len(values)
    calls = sum(len(r["kv_bytes"]) for r in records)
    agent_seconds = sum(sum(r["latency_s"][p]) for r in records for p in ("gfm", "retention", "vlm"))
    steps = sum(int(r["steps"]) for r in records)
    wall = sum(float(r.get("wall_s", 0.0)) for r in records)
    exits = start_room_exits(records)
    rooms = route_room_progress(records)
    return {
        "metrics": metrics,
        "rate_intervals": rate_intervals([r["metrics"] for r in records]),
        "memory": memory,
        "latency_ms": latency,
        "agent_calls": calls,
        "env_steps": steps,
        "agent_ms_per_call": 1000.0 * agent_seconds / calls if calls else None,
        "forced_stops": sum(1 for r in records if r.get("forced_stop")),
        "outcomes": outcome_counts(records),
        "stopped_short": stopped_short_progress(records),
        **({"start_room": exits} if exits is not None else {}),
        **({"route_rooms": rooms} if rooms is not None else {}),
        "wall_s": wall,
        # per process: episode time summed over ranks, so W ranks together run W× this
        "throughput": {"episodes_per_min": 60.0 * len(records) / wall, "steps_per_s": steps / wall} if wall > 0 else None,
    }


def _block(values: list[int]) -> dict[str, float]:
    if not values:
        return {}
    return {"mean": sum(values) / len(values), "peak": float(max(values)), "samples": len(values)}


def write_json(path: Path, data: Any) -> None:
    """Write atomically (a temporary file renamed into place)."""
    tmp = path.with_name(f"{path.name}.tmp.{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=True) + "\n")
    tmp.replace(path)


def load_summary(run_dir: str | Path) -> dict[str, Any]:
    path = Path(run_dir) / "summary.json"
    if not path.is_file():
        raise RunNotFound(f"{path} not found; run `adageovln merge {run_dir}` first (or the run has not started)")
    return json.loads(path.read_text())


def merge_run(run_dir: str | Path, header: dict[str, Any] | None = None) -> dict[str, Any]:
    """Gather every rank's records (offline; ranks that died simply contribute what they wrote),
    order them as planned, write episodes.jsonl and summary.json, and return the summary.

    `header`: run facts to keep (versions, device, budget scaling); by default those of the
    existing summary or of the per-rank `rank*.meta.json` files.
    """
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    plan_path = run_dir / "plan.json"
    if not config_path.is_file() or not plan_path.is_file():
        raise RunNotFound(f"{run_dir} is not an evaluation run folder (needs config.json and plan.json)")
    from adageovln.evaluation.config import EvalConfig

    config = EvalConfig.load(config_path)
    plan = json.loads(plan_path.read_text())
    order = {eid: i for i, eid in enumerate(plan["episodes"])}
    records = [r for r in run_records(run_dir) if str(r["episode_id"]) in order]
    records.sort(key=lambda r: order[str(r["episode_id"])])
    done = {str(r["episode_id"]) for r in records}
    missing = [eid for eid in plan["episodes"] if eid not in done]
    meta = header or _rank_meta(run_dir)
    finished_ranks = sorted(int(p.name.split("of")[0][4:]) for p in run_dir.glob("rank*of*.done"))
    summary = {
        "run": run_dir.name,
        "complete": not missing,
        "episodes": len(records),
        "planned": len(plan["episodes"]),
        "missing": missing,
        "world_size": plan.get("world_size", 1),
        "finished_ranks": finished_ranks,
        **summarize(records),
        **meta,
        "config_hash": config.config_hash(),
        "config": config.to_dict(),
    }
    window_turns = meta.get("checkpoint", {}).get("window_turns")
    if window_turns:  # a dialogue checkpoint (runs before session 19 did not record it)
        summary["stop_turns"] = stop_turns(records, window_turns)
    with open(run_dir / f"episodes.jsonl.tmp.{os.getpid()}", "w", encoding="utf-8") as f:
        f.writelines(json.dumps(r, separators=(",", ":"), allow_nan=True) + "\n" for r in records)
    (run_dir / f"episodes.jsonl.tmp.{os.getpid()}").replace(run_dir / "episodes.jsonl")
    write_json(run_dir / "summary.json", summary)
    return summary


def _rank_meta(run_dir: Path) -> dict[str, Any]:
    for path in sorted(run_dir.glob("rank*of*.meta.json")):
        return json.loads(path.read_text())
    return {}
