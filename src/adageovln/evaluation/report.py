"""`adageovln report RUN`: a static HTML page (no server, no script) per run or ablation suite.

A run report (`RUN/report/index.html`) shows the metric table, how the episodes ended
(`evaluation.outcomes`), memory and speed, the run's facts
(config hash, versions, device, budget scaling), a table of episodes, and for each episode kept
with views: the instruction, the top-down map with the reference path (green) and the trajectory
(blue), the frame strip with the action taken after each frame, the GFM-KV bytes per step, and a
map of which frames' tokens the memory held at each step. A suite report (a folder written by
`adageovln ablate`) shows its tables and figures and links the row runs' reports.

Every number shown from the summary carries `data-key` (its path in summary.json) so tests can
check that the page shows the summary's values.
"""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path
from typing import Any

from adageovln.constants import ACTION_NAMES, SUCCESS_DISTANCE
from adageovln.errors import RunNotFound
from adageovln.evaluation.metrics import rate_intervals
from adageovln.evaluation.outcomes import (
    OUTCOME_LABELS,
    OUTCOMES,
    outcome_counts,
    route_room_line,
    route_room_progress,
    start_room_exits,
    start_room_line,
    stop_turns_line,
    stopped_short_line,
    stopped_short_progress,
)
from adageovln.evaluation.results import load_summary, read_records
from adageovln.evaluation.tables import MEMORY_LABELS, METRIC_COLUMNS, budget_line, interval_line, metric_columns

ACTION_SYMBOLS = {0: "STOP", 1: "↑", 2: "←", 3: "→"}

_STYLE = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 24px; color: #222; max-width: 1200px; }
h1 { font-size: 22px; } h2 { font-size: 18px; margin-top: 28px; border-bottom: 1px solid #ddd; } h3 { font-size: 15px; }
table { border-collapse: collapse; margin: 8px 0; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; } th { background: #f3f3f3; }
td.l, th.l { text-align: left; }
.facts { font-size: 12px; color: #555; } .warn { color: #b00; font-weight: bold; }
.strip { display: flex; overflow-x: auto; gap: 4px; padding-bottom: 6px; }
.strip figure { margin: 0; text-align: center; font-size: 11px; }
.strip img { display: block; width: 112px; }
.row { display: flex; gap: 16px; flex-wrap: wrap; align-items: flex-start; }
.episode { border: 1px solid #ddd; padding: 10px; margin: 14px 0; }
.instruction { background: #f8f8f0; padding: 6px; font-style: italic; }
"""


def _num(value: Any, decimals: int, key: str) -> str:
    text = "n/a" if value is None else f"{value:.{decimals}f}"
    return f'<span data-key="{html.escape(key)}">{text}</span>'


def format_number(value: Any, decimals: int) -> str:
    """How the page writes a number (what the browser test compares with)."""
    return "n/a" if value is None else f"{value:.{decimals}f}"


def _metrics_table(summary: dict[str, Any]) -> str:
    keys = metric_columns(summary)
    cols = {k: (t, s, d) for k, t, s, d in METRIC_COLUMNS}
    head = "".join(f"<th>{cols[k][0]}</th>" for k in keys)
    cells = []
    for k in keys:
        _title, scale, dec = cols[k]
        mean = summary["metrics"]["mean"].get(k)
        cell = _num(None if mean is None else mean * scale, dec, f"metrics.mean.{k}")
        bad = summary["metrics"]["non_finite"].get(k, 0)
        if bad:
            cell += f' <span class="warn" data-key="metrics.non_finite.{k}">{bad}</span> non-finite'
        cells.append(f"<td>{cell}</td>")
    return (f"<table><tr>{head}</tr><tr>{''.join(cells)}</tr></table>"
            "<p class='facts'>SR, SPL, OS, nDTW, SDTW in %; NE and TL in m; means over finite values, "
            "non-finite values counted.</p>")


def _memory_table(summary: dict[str, Any]) -> str:
    rows = []
    for name, label in MEMORY_LABELS.items():
        block = summary.get("memory", {}).get(name)
        if block is not None:
            rows.append(f"<tr><td class='l'>{label}</td><td>{_num(block['mean'], 2, f'memory.{name}.mean')}</td>"
                        f"<td>{_num(block['peak'], 2, f'memory.{name}.peak')}</td></tr>")
    lat = summary.get("latency_ms", {})
    lat_rows = "".join(f"<tr><td class='l'>{k}</td><td>{_num(v, 1, f'latency_ms.{k}')}</td></tr>" for k, v in lat.items())
    return ("<div class='row'><table><tr><th class='l'>memory (MB = 10^6 bytes)</th><th>mean</th><th>peak</th></tr>"
            + "".join(rows) + "</table>"
            + f"<table><tr><th class='l'>latency per step</th><th>ms</th></tr>{lat_rows}</table></div>")


def _facts(summary: dict[str, Any]) -> str:
    cfg = summary["config"]
    parts = [
        f"checkpoint <code>{html.escape(str(summary.get('checkpoint', {}).get('path') or cfg['checkpoint']))}</code> (fusion {html.escape(str(summary.get('checkpoint', {}).get('fusion')))})",
        f"backend {html.escape(cfg['backend'])}, {html.escape(cfg['dataset'])} {html.escape(cfg['split'])}, "
        f"camera preset {html.escape(str(summary.get('env', {}).get('camera_preset', cfg['camera_preset'])))}",
        f"retention {html.escape(cfg['retention'])}, budget {html.escape(str(cfg['budget']))}; max steps {cfg['max_steps']}",
        "forced STOP: " + (f"<span class='warn'>at step {cfg['force_stop_at']} (protocol deviation)</span>"
                           if cfg.get("force_stop_at") else "never (VLN-CE protocol)"),
        f"config hash <code data-key='config_hash'>{summary['config_hash']}</code>",
        "device " + html.escape(json.dumps(summary.get("device", {}))),
        "versions " + html.escape(json.dumps(summary.get("versions", {}))),
    ]
    if "total_layer_tokens" in summary.get("budget_scaling", {}):
        parts.append(html.escape(budget_line(summary["budget_scaling"])))
    status = (f"<span data-key='episodes'>{summary['episodes']}</span> / {summary['planned']} episodes"
              + ("" if summary["complete"] else f" <span class='warn'>incomplete: {len(summary['missing'])} missing</span>"))
    return f"<p>{status}</p><ul class='facts'>" + "".join(f"<li>{p}</li>" for p in parts) + "</ul>"


def _outcome_table(summary: dict[str, Any], records: list[dict[str, Any]]) -> str:
    """Episodes per outcome class (`evaluation.outcomes`); older summaries lack them: from the records."""
    counts = summary.get("outcomes") or outcome_counts(records)
    total = sum(counts.values()) or 1
    rows = "".join(f"<tr><td class='l'>{html.escape(OUTCOME_LABELS[name])}</td>"
                   f"<td><span data-key='outcomes.{name}'>{counts[name]}</span></td>"
                   f"<td>{100.0 * counts[name] / total:.0f}</td></tr>" for name in OUTCOMES)
    stops = (f"<p class='facts'>{html.escape(stop_turns_line(summary['stop_turns']))}</p>"
             if "stop_turns" in summary else "")  # dialogue checkpoints (runs since session 19)
    progress = stopped_short_progress(records) if records else summary.get("stopped_short")
    if progress:
        stops = f"<p class='facts'>{html.escape(stopped_short_line(progress))}</p>" + stops
    exits = start_room_exits(records) if records else summary.get("start_room")
    if exits:  # world runs since session 30
        stops += f"<p class='facts'>{html.escape(start_room_line(exits))}</p>"
    rooms = route_room_progress(records) if records else summary.get("route_rooms")
    if rooms:  # world runs since session 32
        stops += f"<p class='facts'>{html.escape(route_room_line(rooms))}</p>"
    intervals = rate_intervals([r["metrics"] for r in records]) if records else summary.get("rate_intervals")
    if intervals:
        stops = f"<p class='facts'>{html.escape(interval_line(intervals))}</p>" + stops
    return (f"<table><tr><th class='l'>how the episode ended</th><th>episodes</th><th>%</th></tr>{rows}</table>"
            "<p class='facts'>\"within it\": within the success distance at some step (OS); a forced STOP is "
            "not the policy's, so it counts as never stopped.</p>" + stops)


def _episode_table(records: list[dict[str, Any]], max_rows: int) -> str:
    head = "<tr><th class='l'>episode</th><th class='l'>scene</th><th>success</th><th>SPL</th><th>NE (m)</th>" \
           "<th>steps</th><th>stop</th><th>KV mean (MB)</th></tr>"
    rows = []
    for r in records[:max_rows]:
        m = r["metrics"]
        kv = sum(r["kv_bytes"]) / len(r["kv_bytes"]) / 1e6 if r["kv_bytes"] else None
        link = f"<a href='#ep-{html.escape(r['episode_id'])}'>{html.escape(r['episode_id'])}</a>" if "view" in r \
            else html.escape(r["episode_id"])
        stop = "forced" if r.get("forced_stop") else ("yes" if r["stop"] else "no")
        rows.append(f"<tr><td class='l'>{link}</td><td class='l'>{html.escape(r['scene_id'])}</td>"
                    f"<td>{m['success']:.0f}</td><td>{format_number(m['spl'], 3)}</td>"
                    f"<td>{format_number(m['distance_to_goal'], 2)}</td><td>{r['steps']}</td><td>{stop}</td>"
                    f"<td>{format_number(kv, 2)}</td></tr>")
    more = f"<p class='facts'>first {max_rows} of {len(records)} episodes</p>" if len(records) > max_rows else ""
    return f"<table>{head}{''.join(rows)}</table>{more}"


def success_distance(summary: dict[str, Any]) -> float:
    """The run's success distance (m): its env facts' (runs before they recorded it: the protocol's)."""
    return float(summary.get("env", {}).get("success_distance", SUCCESS_DISTANCE))


def _topdown(record: dict[str, Any], summary: dict[str, Any], path: Path) -> bool:
    scenes = summary.get("env", {}).get("scenes_dir")
    if summary.get("env", {}).get("backend") != "world" or not scenes or not Path(scenes).is_dir():
        return False
    from adageovln.envs.world.scenes import SceneStore
    from adageovln.envs.world.topdown import topdown_map

    store = SceneStore(scenes)
    house = store.house(record["scene_id"])
    image = topdown_map(house, reference_path=record["reference_path"], trajectory=record["positions"],
                        goal=record["goal"], success_distance=success_distance(summary), pixels_per_metre=24)
    image.save(path)
    return True


def _episode_view(record: dict[str, Any], summary: dict[str, Any], run_dir: Path, out: Path) -> str:
    from adageovln.evaluation.plots import memory_heatmap, series_plot

    eid = record["episode_id"]
    safe = Path(record["view"]["frames"]).name
    assets = out / "episodes" / safe
    assets.mkdir(parents=True, exist_ok=True)
    frames_src = run_dir / record["view"]["frames"]
    frames = sorted(frames_src.glob("frame_*.jpg"))
    for f in frames:
        shutil.copyfile(f, assets / f.name)
    strip = []
    for i, f in enumerate(frames):
        action = record["actions"][i] if i < len(record["actions"]) else None
        label = "" if action is None else f"<span title='{ACTION_NAMES[action]}'>{ACTION_SYMBOLS[action]}</span>"
        strip.append(f"<figure><img src='episodes/{safe}/{f.name}' alt='frame {i}'><figcaption>{i}: {label}"
                     "</figcaption></figure>")
    parts = [f"<div class='episode' id='ep-{html.escape(eid)}'><h3>episode {html.escape(eid)} "
             f"({html.escape(record['scene_id'])})</h3>",
             f"<p class='instruction' data-episode-instruction='{html.escape(eid)}'>{html.escape(record['instruction'])}</p>",
             f"<p class='facts'>success {record['metrics']['success']:.0f}, SPL {format_number(record['metrics']['spl'], 3)}, "
             f"NE {format_number(record['metrics']['distance_to_goal'], 2)} m, {record['steps']} steps, "
             f"stop {'forced' if record.get('forced_stop') else record['stop']}</p><div class='row'>"]
    if _topdown(record, summary, assets / "topdown.png"):
        parts.append(f"<figure><img src='episodes/{safe}/topdown.png' alt='top-down map' style='max-width:420px'>"
                     "<figcaption>top-down map: reference path (green), trajectory (blue), start (white), goal and "
                     f"{success_distance(summary):g} m success circle (red)</figcaption></figure>")
    else:
        parts.append("<p class='facts'>no top-down map (built-in world runs only)</p>")
    if record["view"]["held"]:
        memory_heatmap(record["view"]["held"], assets / "memory.png")
        parts.append(f"<figure><img src='episodes/{safe}/memory.png' alt='frames held by the memory'>"
                     "<figcaption>which frames' tokens the GFM-KV memory held after each step (fraction over layers and heads)"
                     "</figcaption></figure>")
    series_plot([b / 1e6 for b in record["kv_bytes"]], "GFM-KV (MB)", assets / "kv.png", record["agent_call_steps"])
    parts.append(f"<figure><img src='episodes/{safe}/kv.png' alt='GFM-KV per step'><figcaption>retained GFM-KV per step"
                 "</figcaption></figure></div>")
    parts.append(f"<h3>frames and actions</h3><div class='strip'>{''.join(strip)}</div></div>")
    return "".join(parts)


def _summary_plots(records: list[dict[str, Any]], out: Path, radius: float) -> str:
    """Distance to goal and GFM-KV over the steps of every episode (one line each)."""
    from adageovln.evaluation.plots import episodes_plot

    if not records:
        return ""
    distance = [(list(range(len(r["distance_to_goal"]))), [float("nan") if d is None else d for d in r["distance_to_goal"]])
                for r in records]
    kv = [(r["agent_call_steps"], [b / 1e6 for b in r["kv_bytes"]]) for r in records]
    episodes_plot(distance, "distance to goal (m)", out / "distance.png", hline=radius)
    episodes_plot(kv, "GFM-KV (MB)", out / "kv.png")
    return ("<div class='row'><figure><img src='distance.png' alt='distance to goal per step'><figcaption>geodesic "
            f"distance to goal per step, every episode (dashed: {radius:g} m success distance)</figcaption></figure>"
            "<figure><img src='kv.png' alt='GFM-KV per step'><figcaption>retained GFM-KV per step, every episode"
            "</figcaption></figure></div>")


def write_run_report(run_dir: Path, out: Path, max_episodes: int = 50) -> Path:
    summary = load_summary(run_dir)
    records = read_records(run_dir / "episodes.jsonl")
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    title = f"AdaGeoVLN evaluation: {summary['run']}"
    views = [r for r in records if "view" in r]
    body = [f"<h1>{html.escape(title)}</h1>", _facts(summary), "<h2>Metrics</h2>", _metrics_table(summary),
            "<h2>How the episodes ended</h2>", _outcome_table(summary, records),
            "<h2>Memory and speed</h2>", _memory_table(summary), _summary_plots(records, out, success_distance(summary)),
            "<h2>Episodes</h2>", _episode_table(records, max_episodes),
            "<h2>Episode views</h2>", *(_episode_view(r, summary, run_dir, out) for r in views)]
    if not views:
        body.append("<p class='facts'>no episode kept views (--view-episodes 0)</p>")
    return _write_page(out / "index.html", title, body)


def write_suite_report(suite_dir: Path, out: Path) -> Path:
    tables = sorted(p for p in suite_dir.glob("*.json") if p.stem in ("table3", "table4", "table5", "fig3"))
    if not tables:
        raise RunNotFound(f"{suite_dir} holds no suite table (table3/4/5.json or fig3.json) nor summary.json")
    out.mkdir(parents=True, exist_ok=True)
    body = [f"<h1>AdaGeoVLN ablations: {html.escape(suite_dir.name)}</h1>"]
    for path in tables:
        data = json.loads(path.read_text())
        head = "<tr><th class='l'>Row</th>" + "".join(f"<th>{c}</th>" for c in data["columns"]) + "</tr>"
        decimals = {"SR": 1, "SPL": 1, "OS": 1, "NE": 2, "KV": 2, "Alloc.": 2}
        rows = []
        for i, row in enumerate(data["rows"]):
            run = Path(data["runs"][i])
            report = run / "report" / "index.html"
            label = html.escape(row["label"])
            if (run / "summary.json").is_file():
                write_run_report(run, run / "report")
                label = f"<a href='{html.escape(str(_relative(report, out)))}'>{label}</a>"
            suite = data["suite"]
            cells = "".join(f"<td>{_num(row[c], decimals[c], f'{suite}.rows.{i}.{c}')}</td>" for c in data["columns"])
            rows.append(f"<tr><td class='l'>{label}</td>{cells}</tr>")
        body += [f"<h2>{html.escape(data['title'])}</h2>", f"<table>{head}{''.join(rows)}</table>",
                 "<ul class='facts'>" + "".join(f"<li>{html.escape(n)}</li>" for n in data["notes"]) + "</ul>"]
        for fig in data.get("figures", []):
            shutil.copyfile(fig, out / Path(fig).name)
            body.append(f"<img src='{Path(fig).name}' alt='{Path(fig).stem}' style='max-width:100%'>")
    return _write_page(out / "index.html", f"AdaGeoVLN ablations: {suite_dir.name}", body)


def _relative(target: Path, start: Path) -> Path:
    import os

    return Path(os.path.relpath(target.resolve(), start.resolve()))


def _write_page(path: Path, title: str, body: list[str]) -> Path:
    page = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{_STYLE}</style></head><body>{''.join(body)}</body></html>\n")
    path.write_text(page, encoding="utf-8")
    return path


def write_report(run: str | Path, out: str | Path | None = None, max_episodes: int = 50) -> Path:
    """The report of a run folder (summary.json) or of an ablation suite folder; returns index.html."""
    run = Path(run)
    if not run.is_dir():
        raise RunNotFound(f"{run}: no such run folder")
    target = Path(out) if out is not None else run / "report"
    if (run / "summary.json").is_file():
        return write_run_report(run, target, max_episodes)
    return write_suite_report(run, target)
