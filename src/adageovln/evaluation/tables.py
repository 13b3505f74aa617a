"""Tables of run summaries: the metric table, memory and speed, as plain text and Markdown.

Rates (SR, OS, SPL, nDTW, SDTW) are shown in percent as the paper does, NE / TL in metres; a
metric whose values were all non-finite shows "n/a", and a non-finite count is shown beside it.
"""

from __future__ import annotations

from typing import Any

from adageovln.evaluation.outcomes import (
    outcome_line,
    route_room_line,
    start_room_line,
    stop_turns_line,
    stopped_short_line,
)

# (key in the summary's metrics, column title, scale, decimals)
METRIC_COLUMNS = (
    ("success", "SR", 100.0, 1),
    ("spl", "SPL", 100.0, 1),
    ("oracle_success", "OS", 100.0, 1),
    ("distance_to_goal", "NE", 1.0, 2),
    ("ndtw", "nDTW", 100.0, 1),
    ("sdtw", "SDTW", 100.0, 1),
    ("path_length", "TL", 1.0, 2),
    ("steps", "steps", 1.0, 1),
)


def metric_value(summary: dict[str, Any], key: str) -> float | None:
    """The displayed value (scaled) of a metric, None when absent or all non-finite."""
    for k, _, scale, _ in METRIC_COLUMNS:
        if k == key:
            value = summary["metrics"]["mean"].get(key)
            return None if value is None else value * scale
    raise KeyError(f"unknown metric {key!r}; choose one of {[c[0] for c in METRIC_COLUMNS]}")


def format_metric(summary: dict[str, Any], key: str) -> str:
    decimals = next(d for k, _, _, d in METRIC_COLUMNS if k == key)
    value = metric_value(summary, key)
    text = "n/a" if value is None else f"{value:.{decimals}f}"
    bad = summary["metrics"]["non_finite"].get(key, 0)
    return f"{text} ({bad} non-finite)" if bad else text


def allocated_key(summary: dict[str, Any]) -> str | None:
    """The allocated-memory probe of the run: GPU allocated if on CUDA, else live CPU tensors."""
    for name in ("cuda_allocated_mb", "cpu_live_tensors_mb"):
        if name in summary.get("memory", {}):
            return name
    return None


MEMORY_LABELS = {
    "gfm_kv_mb": "GFM-KV (retained K+V)",
    "cuda_allocated_mb": "GPU allocated (torch.cuda.memory_allocated)",
    "cuda_peak_allocated_mb": "GPU peak allocated (torch.cuda.max_memory_allocated)",
    "cpu_live_tensors_mb": "CPU live tensor bytes (gc scan)",
    "cpu_rss_mb": "CPU process resident memory (RSS)",
}


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def text_table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]
    fmt = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([fmt(headers), fmt(["-" * w for w in widths]), *(fmt(r) for r in rows)])


def metric_columns(summary: dict[str, Any]) -> list[str]:
    """Metric keys present in the summary, in display order."""
    return [k for k, *_ in METRIC_COLUMNS if k in summary["metrics"]["mean"]]


def run_report(summary: dict[str, Any]) -> str:
    """What `adageovln eval` prints at the end: metrics, memory, speed, and the run's facts."""
    cfg = summary["config"]
    keys = metric_columns(summary)
    titles = {k: t for k, t, *_ in METRIC_COLUMNS}
    lines = [
        f"{cfg['dataset']} {cfg['split']} ({summary['env']['backend'] if 'env' in summary else cfg['backend']}): "
        f"{summary['episodes']}/{summary['planned']} episodes"
        + ("" if summary["complete"] else f", INCOMPLETE: {len(summary['missing'])} missing"),
        f"checkpoint {summary.get('checkpoint', {}).get('path') or cfg['checkpoint']} (fusion {summary.get('checkpoint', {}).get('fusion', '?')}), "
        f"retention {cfg['retention']}" + (f" {cfg['budget']}" if cfg.get("budget") is not None else "")
        + (f", forced STOP at step {cfg['force_stop_at']} (labelled protocol deviation)" if cfg.get("force_stop_at") else ""),
        "",
        text_table([titles[k] for k in keys], [[format_metric(summary, k) for k in keys]]),
    ]
    if summary.get("rate_intervals"):  # runs summarised before session 26 lack it
        lines.append(interval_line(summary["rate_intervals"]))
    if "outcomes" in summary:  # runs summarised before session 15 lack it
        lines.append(outcome_line(summary["outcomes"]))
    if "stopped_short" in summary:  # runs summarised before session 25 lack it
        lines.append(stopped_short_line(summary["stopped_short"]))
    if "start_room" in summary:  # world runs from session 30 on
        lines.append(start_room_line(summary["start_room"]))
    if "route_rooms" in summary:  # world runs from session 32 on
        lines.append(route_room_line(summary["route_rooms"]))
    if "stop_turns" in summary:
        lines.append(stop_turns_line(summary["stop_turns"]))
    lines += [
        "",
        "memory (MB = 10^6 bytes)                 mean       peak",
    ]
    for name, label in MEMORY_LABELS.items():
        if name in summary.get("memory", {}):
            block = summary["memory"][name]
            lines.append(f"  {label:<34} {block['mean']:>9.2f}  {block['peak']:>9.2f}")
    lat = summary.get("latency_ms", {})
    if lat:
        parts = ", ".join(f"{k} {v:.1f}" for k, v in lat.items())
        lines += ["", f"latency per step (ms): {parts}; agent {summary['agent_ms_per_call']:.1f} ms per call, "
                      f"{summary['env_steps']} env steps in {summary['wall_s']:.1f} s of episode time"]
    rate = summary.get("throughput")
    if rate:
        cpu = summary.get("device", {}).get("cpu_capability")
        lines.append(f"throughput per process: {rate['episodes_per_min']:.2f} episodes/min, {rate['steps_per_s']:.2f} steps/s"
                     + (f" (CPU capability {cpu})" if cpu else ""))
    scaling = summary.get("budget_scaling", {})
    if "total_layer_tokens" in scaling:
        lines.append(budget_line(scaling))
    device = summary.get("device", {})
    if device:
        lines.append(f"device: {device.get('type')} {device.get('name', '')}; config hash {summary['config_hash']}")
    return "\n".join(lines)


def interval_line(intervals: dict[str, dict[str, Any]]) -> str:
    """One printable line: SR and OS with their Wilson 95% intervals, in percent."""
    titles = {k: t for k, t, *_ in METRIC_COLUMNS}
    parts = [f"{titles[key]} {100.0 * b['successes'] / b['episodes']:.1f} ({100.0 * b['low']:.1f}-{100.0 * b['high']:.1f}, "
             f"{b['successes']} of {b['episodes']})" for key, b in intervals.items()]
    return "Wilson 95% intervals: " + "; ".join(parts)


def budget_line(scaling: dict[str, Any]) -> str:
    return (f"budget {scaling['budget']}: {scaling['total_layer_tokens']:,} layer-tokens over {scaling['layers']} layers "
            f"= {scaling['frame_layers']:.1f} frame-layers at {scaling['tokens_per_frame']} tokens/frame "
            f"(scaled from VGGT-1B's {scaling['reference_tokens_per_frame']} tokens/frame: {scaling['rule']})")
