"""The paper's ablations as named suites: `adageovln ablate table3|table4|table5|fig3`.

Each row of a suite is one evaluation (`run_eval`) in `{out}/rows/{row}-{hash8}`; a row with the
same config in two suites is the same folder and runs once (Table V's "All signals" is Table IV's
"Nav. 900K"; fig3 reuses the rows of Tables III and IV). Rows resume, so rerunning a suite after a
crash continues it. Tables are written as `{out}/{table}.md` and `{out}/{table}.json`.

- table3 (fusion): one checkpoint per fusion variant (none / single_deep / deep_x3 / hierarchical),
  each with the same retention, start_recent 8+48 by default (`FUSION_RETENTION`: navigation
  retention needs the hierarchical fusion's Φ_11, which the other variants lack).
- table4 (retention): start_recent 8+24 and 8+48 (JanusVLN's hybrid incremental update), ghost and
  infinite at 1.2M, navigation at 600K / 800K / 900K; with mean GFM-KV and allocated memory.
- table5 (leave-one-signal-out): navigation at 900K with all signals and without each one.
- fig3: (a) the fusion dot plot of table3 and (b) SR and SPL vs mean allocated memory of table4.

Budgets: presets are defined for VGGT-1B's 1041 tokens per frame and scaled to the GFM's tokens per
frame P by `adageovln.memory.budgets.total_budget` (B = floor(preset · P / 1041), the same number
of frame-layer slots); every table prints the scaled totals under it.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adageovln.errors import ConfigError

FUSION_VARIANTS = ("none", "single_deep", "deep_x3", "hierarchical")
FUSION_LABELS = {"none": "None", "single_deep": "Single deep G23->L2", "deep_x3": "Deep x3 G23",
                 "hierarchical": "Hier. G11/17/23"}
# Where table3 looks for the variant checkpoints without --checkpoints (hierarchical = the shipped one).
FUSION_CHECKPOINT_TEMPLATE = "checkpoints/small-{variant}"
# Table III's memory, the same for every variant: navigation retention reads the relevance encoder
# Φ_11 of the hierarchical fusion, which the none / single_deep / deep_x3 policies do not have, so
# the rows use JanusVLN's start+recent window (--retention changes it).
FUSION_RETENTION = "start_recent_8+48"
DEFAULT_EPISODES = 10
DEFAULT_OUT = "runs/ablate"


@dataclass(frozen=True)
class AblationConfig:
    """What `adageovln ablate` runs: the suite (`table`) and the evaluation settings its rows share.

    `checkpoints`: `VARIANT=PATH` pairs, one checkpoint per fusion variant (table3 / fig3);
    `retention`: the fusion rows' retention (default `FUSION_RETENTION`); `num_episodes` per row
    (default `DEFAULT_EPISODES`); `out`: the suite folder (default `DEFAULT_OUT`); `rows`: run only
    the rows with these labels. The other fields are `EvalConfig`'s (None: its default)."""

    table: str
    checkpoint: str | None = None
    checkpoints: tuple[str, ...] | None = None
    retention: str | None = None
    num_episodes: int | None = None
    episode_selection: str = "spread"
    max_steps: int | None = None
    dataset: str = "r2r"
    split: str = "val_unseen"
    data_dir: str | None = None
    backend: str = "world"
    camera_preset: str | None = None
    device: str = "auto"
    threads: int | None = None
    out: str | None = None
    rows: tuple[str, ...] | None = None
    progress: bool = True


@dataclass(frozen=True)
class Row:
    """One line of a table: its label and the EvalConfig fields it sets."""

    label: str
    fields: dict[str, Any]


@dataclass(frozen=True)
class Suite:
    name: str
    title: str
    rows: Callable[[AblationConfig], list[Row]]
    columns: tuple[str, ...]


def _fusion_rows(config: AblationConfig) -> list[Row]:
    from adageovln.checkpoints import resolve_checkpoint
    from adageovln.errors import CheckpointNotFound

    given = dict(_pair(text) for text in (config.checkpoints or []))
    unknown = set(given) - set(FUSION_VARIANTS)
    if unknown:
        raise ConfigError(f"--checkpoints: unknown fusion variant(s) {sorted(unknown)}; use {list(FUSION_VARIANTS)}")
    rows, missing = [], []
    for variant in FUSION_VARIANTS:
        if variant in given:
            path = given[variant]
        elif config.checkpoints:
            continue
        else:  # hierarchical: the shipped checkpoint
            path = None if variant == "hierarchical" else FUSION_CHECKPOINT_TEMPLATE.format(variant=variant)
        try:
            path = str(resolve_checkpoint(path))
        except CheckpointNotFound:
            missing.append(f"{variant}: {path or 'the shipped checkpoint'}")
            continue
        retention = config.retention or FUSION_RETENTION
        rows.append(Row(FUSION_LABELS[variant], {"checkpoint": path, "fusion": variant, "retention": retention,
                                                 "budget": "900K" if retention.startswith("navigation") else None}))
    if missing or not rows:
        raise CheckpointNotFound(
            "table3 needs one trained checkpoint per fusion variant; missing " + (", ".join(missing) or "all")
            + f". Train each variant (a policy with that fusion mapping) and pass --checkpoints VARIANT=PATH ..., "
              f"or place them at {FUSION_CHECKPOINT_TEMPLATE} (hierarchical: the shipped checkpoint)"
        )
    return rows


def _pair(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise ConfigError(f"--checkpoints takes VARIANT=PATH pairs, got {text!r}")
    key, value = text.split("=", 1)
    return key, value


def _retention_rows(config: AblationConfig) -> list[Row]:
    return [
        Row("Hybrid Inc. (8+24)", {"retention": "start_recent_8+24", "budget": None}),
        Row("Hybrid Inc. (8+48)", {"retention": "start_recent_8+48", "budget": None}),
        Row("GHOST", {"retention": "ghost", "budget": "1.2M"}),
        Row("InfiniteVGGT", {"retention": "infinite", "budget": "1.2M"}),
        Row("Nav. 600K", {"retention": "navigation", "budget": "600K"}),
        Row("Nav. 800K", {"retention": "navigation", "budget": "800K"}),
        Row("Nav. 900K", {"retention": "navigation", "budget": "900K"}),
    ]


def _signal_rows(config: AblationConfig) -> list[Row]:
    return [
        Row("All signals", {"retention": "navigation", "budget": "900K"}),
        Row("w/o Transition", {"retention": "navigation_wo_transition", "budget": "900K"}),
        Row("w/o Confidence", {"retention": "navigation_wo_confidence", "budget": "900K"}),
        Row("w/o Instruction", {"retention": "navigation_wo_instruction", "budget": "900K"}),
    ]


def _figure_rows(config: AblationConfig) -> list[Row]:
    return _fusion_rows(config) + _retention_rows(config)


SUITES: dict[str, Suite] = {
    "table3": Suite("table3", "Geometry fusion (paper Table III)", _fusion_rows, ("SR", "SPL", "OS", "NE")),
    "table4": Suite("table4", "Retention strategies with KV and allocated memory (paper Table IV)", _retention_rows,
                    ("SR", "SPL", "OS", "NE", "KV", "Alloc.")),
    "table5": Suite("table5", "Leave-one-signal-out at 900K (paper Table V)", _signal_rows, ("SR", "SPL", "OS", "NE", "KV")),
    "fig3": Suite("fig3", "SR/SPL of the fusion variants and vs allocated memory (paper Fig. 3)", _figure_rows,
                  ("SR", "SPL", "OS", "NE", "KV", "Alloc.")),
}
_METRIC_OF = {"SR": "success", "SPL": "spl", "OS": "oracle_success", "NE": "distance_to_goal"}


def _slug(label: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", label.lower()).strip("-")


def row_config(config: AblationConfig, row: Row, out: Path):
    """The EvalConfig of one row: the suite's shared flags, then the row's fields."""
    from adageovln.evaluation.config import EvalConfig

    fields: dict[str, Any] = {
        "checkpoint": config.checkpoint, "backend": config.backend, "dataset": config.dataset,
        "split": config.split, "data_dir": config.data_dir, "device": config.device, "threads": config.threads,
        "progress": config.progress, "num_episodes": config.num_episodes or DEFAULT_EPISODES,
        "episode_selection": config.episode_selection,
    }
    if config.max_steps is not None:
        fields["max_steps"] = config.max_steps
    if config.camera_preset is not None:
        fields["camera_preset"] = config.camera_preset
    fields.update(row.fields)
    probe = EvalConfig(**fields)
    fields["output_dir"] = str(out / "rows" / f"{_slug(row.label)}-{probe.config_hash()[:8]}")
    return EvalConfig(**fields)


def row_values(summary: dict[str, Any]) -> dict[str, Any]:
    """The numbers of one table row (percent for rates, metres for NE, MB for memory)."""
    from adageovln.evaluation.tables import allocated_key, metric_value

    values: dict[str, Any] = {col: metric_value(summary, key) for col, key in _METRIC_OF.items()}
    values["KV"] = summary["memory"].get("gfm_kv_mb", {}).get("mean")
    alloc = allocated_key(summary)
    values["Alloc."] = summary["memory"][alloc]["mean"] if alloc else None
    values["alloc_probe"] = alloc
    values["non_finite"] = {k: v for k, v in summary["metrics"]["non_finite"].items() if v}
    values["episodes"] = summary["episodes"]
    return values


def format_table(suite: Suite, rows: list[dict[str, Any]], markdown: bool) -> str:
    from adageovln.evaluation.tables import markdown_table, text_table

    decimals = {"SR": 1, "SPL": 1, "OS": 1, "NE": 2, "KV": 2, "Alloc.": 2}
    headers = ["Row", *suite.columns]
    body = [[r["label"], *("n/a" if r[c] is None else f"{r[c]:.{decimals[c]}f}" for c in suite.columns)] for r in rows]
    return markdown_table(headers, body) if markdown else text_table(headers, body)


def _notes(suite: Suite, rows: list[dict[str, Any]], summaries: list[dict[str, Any]]) -> list[str]:
    from adageovln.evaluation.tables import MEMORY_LABELS

    notes = [f"{rows[0]['episodes']} episodes per row; SR/SPL/OS in %, NE in m, memory in MB (10^6 bytes), "
             "means over every agent step."]
    probes = {r["alloc_probe"] for r in rows if r["alloc_probe"]}
    if "Alloc." in suite.columns and probes:
        notes.append("Alloc. = " + "; ".join(MEMORY_LABELS[p] for p in sorted(probes)) + ".")
    scaled = [(r["label"], s["budget_scaling"]) for r, s in zip(rows, summaries, strict=True)
              if "total_layer_tokens" in s.get("budget_scaling", {})]
    if scaled:
        p = scaled[0][1]["tokens_per_frame"]
        notes.append(f"Budget scaling: B = floor(preset x {p} / 1041) layer-tokens (the GFM has {p} tokens per frame, "
                     f"VGGT-1B at 518x392 has 1041): " + "; ".join(
                         f"{label}: {s['budget']} -> {s['total_layer_tokens']:,} ({s['frame_layers']:.1f} frame-layers)"
                         for label, s in scaled) + ".")
    frames = [(r["label"], s["budget_scaling"]) for r, s in zip(rows, summaries, strict=True)
              if "start_frames" in s.get("budget_scaling", {})]
    if frames:
        notes.append("Frame windows are not scaled: " + "; ".join(
            f"{label}: first {s['start_frames']} + last {s['recent_frames']} frames" for label, s in frames) + ".")
    bad = [f"{r['label']}: {r['non_finite']}" for r in rows if r["non_finite"]]
    if bad:
        notes.append("Non-finite values (left out of the means): " + "; ".join(bad) + ".")
    return notes


def run_suite(ablation: AblationConfig) -> str:
    """Run (or resume) every row of the suite, write its tables (and plots), return what to print."""
    from adageovln.evaluation.runner import run_eval

    suite = SUITES[ablation.table]
    out = Path(ablation.out or DEFAULT_OUT)
    rows = suite.rows(ablation)
    if ablation.rows:
        wanted = set(ablation.rows)
        unknown = wanted - {r.label for r in rows}
        if unknown:
            raise ConfigError(f"--rows: {sorted(unknown)} are not rows of {suite.name}; rows: {[r.label for r in rows]}")
        rows = [r for r in rows if r.label in wanted]
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    summaries, pending = [], []
    for row in rows:
        config = row_config(ablation, row, out)
        if ablation.progress:
            print(f"[{suite.name}] {row.label}: {config.output_dir}", flush=True)
        summary = run_eval(config, resume=True)
        if summary is None:
            pending.append(row.label)
        summaries.append(summary)
    if pending:
        return (f"rows {pending} are still running on other ranks; rerun `adageovln ablate {suite.name}` with the "
                f"same flags once they finish to print the table (finished rows are not rerun)")
    values = [{"label": row.label, "run": s["run"], **row_values(s)} for row, s in zip(rows, summaries, strict=True)]
    notes = _notes(suite, values, summaries)
    wall = time.perf_counter() - start
    result = {"suite": suite.name, "title": suite.title, "columns": list(suite.columns), "rows": values,
              "notes": notes, "wall_s": wall, "runs": [str(row_config(ablation, r, out).output_dir) for r in rows],
              "device": summaries[0].get("device"), "checkpoints": sorted({s["config"]["checkpoint"] for s in summaries})}
    text = [f"{suite.title}", "", format_table(suite, values, markdown=False), "", *notes]
    figures = []
    if suite.name == "fig3":
        from adageovln.evaluation.plots import fusion_dot_plot, retention_memory_plot

        fusion = [v for v in values if v["label"] in FUSION_LABELS.values()]
        retention = [v for v in values if v["label"] not in FUSION_LABELS.values()]
        figures = [str(fusion_dot_plot(fusion, out / "fig3a_fusion.png")),
                   str(retention_memory_plot(retention, out / "fig3b_retention_memory.png"))]
        result["figures"] = figures
        text.append("figures: " + ", ".join(figures))
    markdown = [f"## {suite.title}", "", format_table(suite, values, markdown=True), "", *(f"- {n}" for n in notes)]
    markdown += [f"\n![{Path(f).stem}]({Path(f).name})" for f in figures]
    (out / f"{suite.name}.md").write_text("\n".join(markdown) + "\n")
    (out / f"{suite.name}.json").write_text(json.dumps(result, indent=2) + "\n")
    text.append(f"wrote {out / (suite.name + '.md')} and .json in {wall:.0f} s")
    return "\n".join(text)
