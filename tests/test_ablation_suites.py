"""Ablation suites on the tiny preset: rows are runs, tables equal the runs' summaries, rows are
shared between suites, fig3 writes non-blank PNGs, missing variant checkpoints are named."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from eval_support import save_tiny_checkpoint

from adageovln.cli import build_parser
from adageovln.cli.evaluation import ablation_config
from adageovln.evaluation.ablation import run_suite
from adageovln.evaluation.tables import metric_value


@pytest.fixture(autouse=True)
def _keep_threads():
    previous = torch.get_num_threads()
    yield
    torch.set_num_threads(previous)


def _args(table, world, out, *extra):
    return ablation_config(build_parser().parse_args(["ablate", table, "--data-dir", str(world), "--num-episodes", "1",
                                                      "--max-steps", "6", "--threads", "1", "--out", str(out),
                                                      "--no-progress", *extra]))


@pytest.fixture(scope="module")
def fig3(tiny_checkpoint, tiny_world, tmp_path_factory):
    none = save_tiny_checkpoint(tmp_path_factory.mktemp("ckpt_none") / "none", mapping="none", seed=1)
    out = tmp_path_factory.mktemp("ablate")
    args = _args("fig3", tiny_world, out, "--checkpoint", str(tiny_checkpoint),
                 "--checkpoints", f"none={none}", f"hierarchical={tiny_checkpoint}",
                 "--rows", "None", "Hier. G11/17/23", "Hybrid Inc. (8+24)", "Nav. 600K")
    text = run_suite(args)
    return out, text, args


def test_fig3_table_equals_the_row_summaries(fig3):
    out, text, _ = fig3
    data = json.loads((out / "fig3.json").read_text())
    assert [r["label"] for r in data["rows"]] == ["None", "Hier. G11/17/23", "Hybrid Inc. (8+24)", "Nav. 600K"]
    for row, run in zip(data["rows"], data["runs"], strict=True):
        summary = json.loads((out / "rows" / run.split("/rows/")[1] / "summary.json").read_text())
        assert row["SR"] == metric_value(summary, "success") and row["NE"] == metric_value(summary, "distance_to_goal")
        assert row["KV"] == summary["memory"]["gfm_kv_mb"]["mean"]
        assert row["Alloc."] == summary["memory"]["cpu_live_tensors_mb"]["mean"]
    fusions = [json.loads((out / "rows" / r.split("/rows/")[1] / "summary.json").read_text())["checkpoint"]["fusion"]
               for r in data["runs"][:2]]
    assert fusions == ["none", "hierarchical"]
    md = (out / "fig3.md").read_text()
    assert "| Row | SR | SPL | OS | NE | KV | Alloc. |" in md and "Nav. 600K" in md
    # the scaling printed beside the table: tiny GFM, 21 tokens per frame
    assert f"Nav. 600K: 600K -> {600_000 * 21 // 1041:,}" in text
    assert "first 8 + last 24 frames" in text and "CPU live tensor bytes" in text


def test_fig3_writes_non_blank_pngs(fig3):
    from PIL import Image

    out, _, _ = fig3
    for name in ("fig3a_fusion.png", "fig3b_retention_memory.png"):
        pixels = np.asarray(Image.open(out / name).convert("L"), dtype=np.float32)
        assert pixels.shape[0] > 100 and pixels.std() > 5


def test_a_row_shared_by_two_suites_runs_once(fig3, tiny_checkpoint, tiny_world):
    out, _, _ = fig3
    before = sorted(p.name for p in (out / "rows").iterdir())
    text = run_suite(_args("table4", tiny_world, out, "--checkpoint", str(tiny_checkpoint), "--rows", "Nav. 600K"))
    assert sorted(p.name for p in (out / "rows").iterdir()) == before  # resumed fig3's row, nothing new
    table4 = json.loads((out / "table4.json").read_text())
    fig = json.loads((out / "fig3.json").read_text())
    assert table4["rows"][0]["SR"] == fig["rows"][3]["SR"] and "Nav. 600K" in text


def test_table3_names_missing_variant_checkpoints(tiny_world, tmp_path, tiny_checkpoint):
    args = _args("table3", tiny_world, tmp_path, "--checkpoints", f"hierarchical={tiny_checkpoint}",
                 f"deep_x3={tmp_path / 'nowhere'}")
    with pytest.raises(FileNotFoundError, match=r"deep_x3: .*nowhere"):
        run_suite(args)
    with pytest.raises(ValueError, match="unknown fusion variant"):
        run_suite(_args("table3", tiny_world, tmp_path, "--checkpoints", f"hier={tiny_checkpoint}"))


def test_suite_report_shows_the_tables_and_links_the_rows(fig3):
    from adageovln.evaluation.report import format_number, write_report

    out, _, _ = fig3
    index = write_report(out)
    page = index.read_text()
    data = json.loads((out / "fig3.json").read_text())
    for i, row in enumerate(data["rows"]):
        assert f'data-key="fig3.rows.{i}.KV">{format_number(row["KV"], 2)}<' in page
    assert "fig3a_fusion.png" in page and (index.parent / "fig3b_retention_memory.png").is_file()
    tables = [json.loads(p.read_text()) for p in out.glob("*.json")]  # fig3, and table4 from the sharing test
    assert page.count("/report/index.html'>") == sum(len(t["rows"]) for t in tables)  # every row links its run
