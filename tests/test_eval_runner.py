"""The evaluation runner on the tiny preset and a tiny built world: records, summary, resume after
SIGKILL, sharding across 2 torchrun processes, merge with a dead rank, labelled forced STOP."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from eval_support import MAX_STEPS, cli_env, config_flags, eval_config, python_cli, run_cli

from adageovln.data.episodes import Episode
from adageovln.errors import RunFolderError
from adageovln.evaluation.config import EvalConfig
from adageovln.evaluation.metrics import aggregate
from adageovln.evaluation.results import merge_run, rank_file, read_records, repair_tail
from adageovln.evaluation.runner import (
    Shard,
    check_inputs,
    load_policy,
    plan_episodes,
    prepare_run_dir,
    run_eval,
    shard_episodes,
)

REPO_ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # the runner sets one thread; restored after


@pytest.fixture(scope="module")
def reference_run(tiny_checkpoint, tiny_world, tmp_path_factory):
    """One uninterrupted single-process run of the 3 episodes."""
    out = tmp_path_factory.mktemp("runs") / "reference"
    summary = run_eval(eval_config(tiny_checkpoint, tiny_world, out), shard=Shard(0, 1))
    return out, summary


def _comparable(summary):
    """What must not depend on how the run was executed: metrics and the GFM-KV bytes."""
    return {"metrics": summary["metrics"], "kv": summary["memory"]["gfm_kv_mb"], "episodes": summary["episodes"],
            "hash": summary["config_hash"], "env_steps": summary["env_steps"]}


def test_records_hold_every_field_and_summary_is_their_aggregate(reference_run):
    out, summary = reference_run
    records = read_records(rank_file(out, 0, 1))
    assert [r["episode_id"] for r in records] == json.loads((out / "plan.json").read_text())["episodes"]
    assert len(records) == 3 and summary["complete"] and summary["missing"] == []
    for r in records:
        steps = r["steps"]
        assert 1 <= steps <= MAX_STEPS and len(r["actions"]) == steps
        assert len(r["positions"]) == len(r["distance_to_goal"]) == len(r["headings"]) == steps + 1
        assert r["metrics"]["steps"] == steps
        assert r["forced_stop"] is False
        assert r["stop"] == (r["actions"][-1] == 0)
        if not r["stop"]:
            assert steps == MAX_STEPS and r["metrics"]["success"] == 0.0  # a timeout fails
        assert len(r["kv_bytes"]) == len(r["latency_s"]["vlm"]) == len(r["agent_call_steps"]) >= 1
        # the argmax stops exactly at the first call whose STOP token tops the others
        assert len(r["p_stop"]) == len(r["stop_won"]) == len(r["agent_call_steps"])
        assert all(0.0 <= p <= 1.0 for p in r["p_stop"])
        assert r["stop_won"] == [False] * (len(r["stop_won"]) - 1) + [r["stop"]]
        assert r["blocked_calls"] == 0  # turn_when_blocked is off
        assert "subgoal_probs" not in r  # the checkpoint has no sub-goal head
        assert all(b > 0 for b in r["kv_bytes"]) and len(r["latency_s"]["env"]) == steps
        assert r["memory"]["cpu_rss"]["peak"] > 0 and r["memory"]["cpu_live_tensors"]["mean"] > 0
        assert r["memory"]["gfm_kv"]["peak"] == max(r["kv_bytes"]) and r["memory"]["gfm_kv"]["samples"] == len(r["kv_bytes"])
    assert aggregate([r["metrics"] for r in records]) == summary["metrics"]
    kv = [b for r in records for b in r["kv_bytes"]]
    assert summary["memory"]["gfm_kv_mb"]["mean"] == pytest.approx(sum(kv) / len(kv) / 1e6)
    assert summary["memory"]["gfm_kv_mb"]["peak"] == pytest.approx(max(kv) / 1e6)
    assert summary["config"] == EvalConfig.load(out / "config.json").to_dict()
    assert summary["config_hash"] == EvalConfig.load(out / "config.json").config_hash()
    assert summary["versions"]["torch"] == torch.__version__ and summary["device"]["type"] == "cpu"
    assert summary["budget_scaling"]["total_layer_tokens"] == 21 * 24 * 4
    assert summary["checkpoint"]["window_turns"] is None and "stop_turns" not in summary  # a per-step checkpoint
    views = [r for r in records if "view" in r]
    assert len(views) == 1
    held = views[0]["view"]["held"]
    assert len(held) == len(views[0]["kv_bytes"]) and all(len(h) == i + 1 for i, h in enumerate(held))
    assert all(0.0 <= v <= 1.0 for h in held for v in h) and held[0][0] == 1.0
    frames = sorted((out / views[0]["view"]["frames"]).glob("frame_*.jpg"))
    assert len(frames) == views[0]["steps"]  # the start frame and one per step before the end


def test_resume_after_sigkill_gives_the_same_summary(reference_run, tiny_checkpoint, tiny_world, tmp_path):
    out = tmp_path / "killed"
    child = subprocess.Popen(python_cli("eval", *config_flags(tiny_checkpoint, tiny_world, out)), env=cli_env(),
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    path = rank_file(out, 0, 1)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and child.poll() is None:
        if path.exists() and len(read_records(path)) >= 1:
            break
        time.sleep(0.05)
    assert child.poll() is None, f"the run ended before it could be killed: {child.stderr.read().decode()[-2000:]}"
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    before = read_records(path)
    assert 1 <= len(before) < 3 and not (out / "summary.json").exists()
    resumed = run_eval(eval_config(tiny_checkpoint, tiny_world, out), resume=True, shard=Shard(0, 1))
    after = read_records(path)
    assert [r["episode_id"] for r in after[: len(before)]] == [r["episode_id"] for r in before]  # nothing redone
    assert len(after) == 3
    assert _comparable(resumed) == _comparable(reference_run[1])


def test_two_torchrun_processes_merged_equal_one_process(reference_run, tiny_checkpoint, tiny_world, tmp_path):
    out = tmp_path / "sharded"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "adageovln.cli", "eval", *config_flags(tiny_checkpoint, tiny_world, out)]
    done = subprocess.run(cmd, env=cli_env(), capture_output=True, text=True, timeout=240, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = [read_records(rank_file(out, r, 2)) for r in (0, 1)]
    assert all(ranks) and {r["rank"] for r in ranks[1]} == {1}
    planned = json.loads((out / "plan.json").read_text())["episodes"]
    assert sorted(r["episode_id"] for rs in ranks for r in rs) == sorted(planned)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["finished_ranks"] == [0, 1]
    assert _comparable(summary) == _comparable(reference_run[1])
    assert _comparable(merge_run(out)) == _comparable(reference_run[1])  # offline merge: same result


def test_eval_workers_merged_equal_one_process(reference_run, tiny_checkpoint, tiny_world, tmp_path):
    out = tmp_path / "workers"
    flags = config_flags(tiny_checkpoint, tiny_world, out)
    flags[flags.index("--workers") + 1] = "2"
    done = run_cli("eval", *flags, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = [read_records(rank_file(out, r, 2)) for r in (0, 1)]
    assert all(ranks) and {r["rank"] for r in ranks[1]} == {1}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["finished_ranks"] == [0, 1]
    assert _comparable(summary) == _comparable(reference_run[1])
    assert "SR" in done.stdout  # the parent prints the merged table


def test_workers_default_to_the_cores_on_cpu_and_never_exceed_the_episodes(monkeypatch):
    from adageovln.evaluation import workers

    monkeypatch.setattr(workers.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    assert workers.resolve_workers(EvalConfig(device="cpu"), 10) == 4
    assert workers.resolve_workers(EvalConfig(device="cpu"), 3) == 3
    assert workers.resolve_workers(EvalConfig(device="cpu"), None) == 4
    assert workers.resolve_workers(EvalConfig(device="cpu", workers=2), 10) == 2
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert workers.resolve_workers(EvalConfig(device="auto"), 10) == 1
    with pytest.raises(ValueError, match="workers"):
        EvalConfig(workers=0)
    assert EvalConfig(workers=3).config_hash() == EvalConfig().config_hash()  # how it runs, not what it measures


def test_merge_works_when_a_rank_died(reference_run, tmp_path):
    src, _ = reference_run
    out = tmp_path / "dead_rank"
    out.mkdir()
    for name in ("config.json", "plan.json", "rank0of1.meta.json"):
        (out / name).write_text((src / name).read_text())
    plan = json.loads((src / "plan.json").read_text())
    (out / "plan.json").write_text(json.dumps({**plan, "world_size": 2}))
    records = read_records(rank_file(src, 0, 1))
    text = "".join(json.dumps(r) + "\n" for r in records[:2])
    rank_file(out, 0, 2).write_text(text + '{"episode_id": "trunc')  # rank 0 was killed mid-write
    summary = merge_run(out)
    assert summary["complete"] is False and summary["episodes"] == 2
    assert summary["missing"] == [records[2]["episode_id"]] and summary["finished_ranks"] == []
    assert summary["metrics"] == aggregate([r["metrics"] for r in records[:2]])
    repair_tail(rank_file(out, 0, 2))
    assert rank_file(out, 0, 2).read_text() == text


def test_a_broken_line_inside_a_rank_file_is_an_error(tmp_path):
    path = tmp_path / "episodes.rank0of1.jsonl"
    path.write_text('{"episode_id": "1"}\nnot json\n{"episode_id": "2"}\n')
    with pytest.raises(ValueError, match=r"episodes.rank0of1.jsonl:2"):
        read_records(path)


def test_forced_stop_only_with_the_flag_and_labelled(tiny_checkpoint, tiny_world, tmp_path):
    summary = run_eval(eval_config(tiny_checkpoint, tiny_world, tmp_path / "forced", num_episodes=2, max_steps=50,
                                   force_stop_at=3, view_episodes=0), shard=Shard(0, 1))
    records = read_records(rank_file(tmp_path / "forced", 0, 1))
    for r in records:
        assert r["steps"] <= 4 and r["actions"][-1] == 0
        assert r["forced_stop"] == (r["steps"] == 4 and 0 not in r["actions"][:-1])
    assert summary["forced_stops"] == sum(r["forced_stop"] for r in records)
    assert summary["config"]["force_stop_at"] == 3


def test_plan_groups_by_scene_and_shards_rank_world():
    def ep(i, scene):
        return Episode(str(i), str(i), scene, (0, 0, 0), (0, 0, 0, 1), (1, 0, 1), 3.0, [], "go")

    episodes = [ep(i, s) for i, s in enumerate("bababcaac")]
    spread = plan_episodes(episodes, 3)  # indices 0, 3, 6 of the file, by scene
    assert [e.episode_id for e in spread] == ["3", "6", "0"]
    assert plan_episodes(episodes, None) == plan_episodes(episodes, 20) == plan_episodes(episodes, None, "first")
    with pytest.raises(ValueError, match="selection"):
        plan_episodes(episodes, 3, "random")
    planned = plan_episodes(episodes, 8, "first")
    assert [e.scene_id for e in planned] == list("aaaabbbc")  # the first 8 of the file, by scene
    assert [e.episode_id for e in planned] == ["1", "3", "6", "7", "0", "2", "4", "5"]
    # houses: every scene's share as equal as can be, spread inside the scene
    by_house = plan_episodes(episodes, 5, "houses")
    assert [e.scene_id for e in by_house] == list("aabbc")
    assert [e.episode_id for e in by_house] == ["1", "6", "0", "2", "5"]  # a: 1 3 6 7; b: 0 2 4; c: 5 8
    assert [e.scene_id for e in plan_episodes(episodes, 8, "houses")] == list("aaabbbcc")  # c has only 2
    assert plan_episodes(episodes, 9, "houses") == plan_episodes(episodes, None)
    # an interleaved file (path p in scene p mod 4, one episode each): spread misses scenes, houses does not
    interleaved = [ep(i, "abcd"[(i // 2) % 4]) for i in range(40)]
    assert len({e.scene_id for e in plan_episodes(interleaved, 5)}) < 4
    assert sorted(e.scene_id for e in plan_episodes(interleaved, 5, "houses")) == list("aabcd")
    shards = [shard_episodes(planned, Shard(r, 3)) for r in range(3)]
    ids = [e.episode_id for s in shards for e in s]
    assert sorted(ids) == sorted(e.episode_id for e in planned) and len(set(ids)) == len(ids)
    assert [e.episode_id for e in shards[0]] == ["1", "7", "4"]  # the scene-grouped plan [0::3]
    assert [len(s) for s in shards] == [3, 3, 2]  # balanced
    with pytest.raises(ValueError, match="RANK"):
        os.environ["RANK"], os.environ["WORLD_SIZE"] = "2", "2"
        try:
            Shard.from_env()
        finally:
            del os.environ["RANK"], os.environ["WORLD_SIZE"]


def test_paths_run_only_the_episodes_of_those_reference_paths(tiny_checkpoint, tiny_world, tmp_path):
    from adageovln.cli.common import path_range
    from adageovln.errors import DatasetError

    every = check_inputs(eval_config(tiny_checkpoint, tiny_world, tmp_path / "a", num_episodes=None))
    order = sorted({e.trajectory_id for e in every}, key=str)
    assert len(order) == 3  # the tiny world's three val_unseen paths
    tail = check_inputs(eval_config(tiny_checkpoint, tiny_world, tmp_path / "b", num_episodes=None, paths=(1, None)))
    assert sorted(e.trajectory_id for e in tail) == sorted(e.trajectory_id for e in every if e.trajectory_id != order[0])
    one = check_inputs(eval_config(tiny_checkpoint, tiny_world, tmp_path / "c", num_episodes=None, paths=(1, 2)))
    assert [e.trajectory_id for e in one] == [order[1]]
    with pytest.raises(DatasetError, match=r"has 3 reference paths, none in --paths 5:"):
        check_inputs(eval_config(tiny_checkpoint, tiny_world, tmp_path / "d", paths=(5, None)))
    for bad in ((2, 2), (-1, 3), (0, 1, 2)):
        with pytest.raises(ValueError, match="EvalConfig.paths"):
            eval_config(tiny_checkpoint, tiny_world, tmp_path / "e", paths=bad)
    assert path_range("0:340") == (0, 340) and path_range("7:") == (7, None)
    # a run without paths keeps the hash it had before the field existed
    plain = eval_config(tiny_checkpoint, tiny_world, tmp_path / "f")
    assert "paths" not in plain.measured_dict()
    assert eval_config(tiny_checkpoint, tiny_world, tmp_path / "f", paths=(0, 2)).config_hash() != plain.config_hash()


def test_a_run_folder_of_another_config_is_refused(reference_run, tiny_checkpoint, tiny_world):
    out, _ = reference_run
    with pytest.raises(ValueError, match=r"different evaluation .*max_steps"):
        run_eval(eval_config(tiny_checkpoint, tiny_world, out, max_steps=MAX_STEPS + 1), resume=True, shard=Shard(0, 1))
    with pytest.raises(FileExistsError, match="--resume"):
        run_eval(eval_config(tiny_checkpoint, tiny_world, out), shard=Shard(0, 1))


def test_a_rank_refuses_its_own_earlier_results_but_not_its_peers(tiny_checkpoint, tiny_world, tmp_path):
    from adageovln.evaluation.runner import prepare_run_dir

    out = tmp_path / "run"
    config = eval_config(tiny_checkpoint, tiny_world, out)
    prepare_run_dir(config, False, Shard(0, 2))
    rank_file(out, 0, 2).write_text("")  # rank 0 of this run got there first
    assert prepare_run_dir(config, False, Shard(1, 2)) == out
    with pytest.raises(FileExistsError, match="--resume"):
        prepare_run_dir(config, False)  # not a rank: any results are earlier ones
    rank_file(out, 1, 2).write_text("")
    with pytest.raises(FileExistsError, match="--resume"):
        prepare_run_dir(config, False, Shard(1, 2))
    rank_file(out, 1, 2).unlink()
    rank_file(out, 0, 1).write_text("")  # another world size: an earlier run
    with pytest.raises(FileExistsError, match="--resume"):
        prepare_run_dir(config, False, Shard(1, 2))


def test_the_main_job_runs_from_any_folder_and_its_run_resumes_from_another(tiny_world, tmp_path):
    """The shipped checkpoint comes with the package, and the run's config.json works from any folder."""
    first, second = tmp_path / "a", tmp_path / "b"
    first.mkdir()
    second.mkdir()
    flags = ["--data-dir", str(tiny_world), "--num-episodes", "1", "--max-steps", "3", "--workers", "1", "--no-progress"]
    done = subprocess.run(python_cli("eval", *flags, "--out", "runs/m"), env=cli_env(), cwd=first,
                          capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    run = first / "runs" / "m"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["checkpoint"]["path"] == str(REPO_ROOT / "checkpoints" / "small") and summary["episodes"] == 1
    assert EvalConfig.load(run / "config.json").checkpoint is None  # the shipped one, wherever it is installed
    records = read_records(rank_file(run, 0, 1))
    again = subprocess.run(python_cli("eval", "--config", str(run / "config.json"), "--out", str(run), "--resume",
                                      "--no-progress"), env=cli_env(), cwd=second, capture_output=True, text=True,
                           timeout=300, check=False)
    assert again.returncode == 0, again.stderr
    assert read_records(rank_file(run, 0, 1)) == records and len(records) == 1  # resumed: nothing ran again


def test_the_run_identity_is_the_checkpoint_not_how_its_path_is_spelled(tiny_checkpoint, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shutil.copytree(tiny_checkpoint, tmp_path / "ck")
    shutil.copytree(tiny_checkpoint, tmp_path / "copy")
    spellings = ["ck", "./ck/", str(tmp_path / "ck"), str(tmp_path / "copy")]
    assert len({EvalConfig(checkpoint=c).config_hash() for c in spellings}) == 1
    started = EvalConfig(checkpoint="ck", output_dir="run", progress=False)
    prepare_run_dir(started, False)
    rank_file(tmp_path / "run", 0, 1).write_text(json.dumps({"episode_id": "1"}) + "\n")
    assert prepare_run_dir(EvalConfig(checkpoint="./ck/", output_dir="run"), True).resolve() == tmp_path / "run"
    weights = tmp_path / "copy" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-4] + bytes(4))  # other weights: another evaluation
    with pytest.raises(RunFolderError, match=r"fields differ: \['checkpoint'\]"):
        prepare_run_dir(EvalConfig(checkpoint="copy", output_dir="run"), True)
    expected, saved = started.config_hash(), EvalConfig.load(tmp_path / "run" / "config.json")
    shutil.rmtree(tmp_path / "ck")  # the run's config still says what it measured (merge, compare)
    assert saved.config_hash() == expected


def test_a_failed_start_is_taken_over_but_recorded_results_never(tiny_checkpoint, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"checkpoint": str(tiny_checkpoint), "retention": "full"}))
    (out / "plan.json").write_text(json.dumps({"episodes": ["7"], "world_size": 1}))
    corrected = EvalConfig(checkpoint=str(tiny_checkpoint), retention="ghost", output_dir=str(out))
    assert prepare_run_dir(corrected, False) == out
    assert EvalConfig.load(out / "config.json").retention == "ghost" and not (out / "plan.json").exists()
    rank_file(out, 0, 1).write_text(json.dumps({"episode_id": "1"}) + "\n")
    with pytest.raises(RunFolderError, match="different evaluation"):
        prepare_run_dir(EvalConfig(checkpoint=str(tiny_checkpoint), retention="full", output_dir=str(out)), False)
    assert rank_file(out, 0, 1).read_text() == json.dumps({"episode_id": "1"}) + "\n"


def test_build_folders_of_dead_processes_are_removed(tmp_path):
    from adageovln.evaluation.world_data import remove_stale_builds

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    dead = tmp_path / f"r2r_val_unseen_g1_abc.building.{gone.stdout.strip()}"
    live = tmp_path / f"r2r_val_unseen_g1_abc.building.{os.getpid()}"
    for folder in (dead, live):
        (folder / "scenes").mkdir(parents=True)
    assert remove_stale_builds(tmp_path) == [dead]
    assert not dead.exists() and live.exists()


def test_fusion_variant_must_match_the_checkpoint(tiny_checkpoint, tiny_world, tmp_path):
    with pytest.raises(ValueError, match="trained with fusion 'hierarchical'"):
        run_eval(eval_config(tiny_checkpoint, tiny_world, tmp_path / "f", fusion="deep_x3"), shard=Shard(0, 1))


def test_a_checkpoint_with_a_sub_goal_head_records_its_probabilities_at_every_call(tiny_world, tmp_path):
    from adageovln.policy import AdaGeoVLNPolicy

    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", processor={"prompt_mode": "dialogue", "window_turns": 4})
    policy.add_subgoal_head(2, "goal_view")
    policy.save_pretrained(tmp_path / "headed")
    run_eval(eval_config(tmp_path / "headed", tiny_world, tmp_path / "run", num_episodes=2, max_steps=12,
                         view_episodes=0), shard=Shard(0, 1))
    for r in read_records(rank_file(tmp_path / "run", 0, 1)):
        assert r["subgoal_target"] == "goal_view"
        assert len(r["subgoal_probs"]) == len(r["agent_call_steps"])
        assert all(len(p) == 2 and abs(sum(p) - 1.0) < 1e-5 for p in r["subgoal_probs"])


def test_window_turns_change_a_dialogue_checkpoints_windows_and_refuse_a_per_step_one(tiny_checkpoint, tiny_world, tmp_path):
    from adageovln.errors import ConfigError
    from adageovln.policy import AdaGeoVLNPolicy

    torch.manual_seed(0)
    AdaGeoVLNPolicy.from_preset("tiny", processor={"prompt_mode": "dialogue", "window_turns": 8}).save_pretrained(tmp_path / "d")
    policy = load_policy(eval_config(tmp_path / "d", tiny_world, tmp_path / "r", window_turns=2), torch.device("cpu"))
    assert policy.processor.config.window_turns == 2
    assert load_policy(eval_config(tmp_path / "d", tiny_world, tmp_path / "r"), torch.device("cpu")).processor.config.window_turns == 8
    summary = run_eval(eval_config(tmp_path / "d", tiny_world, tmp_path / "w2", num_episodes=2, window_turns=2,
                                   view_episodes=0), shard=Shard(0, 1))
    records = read_records(rank_file(tmp_path / "w2", 0, 1))
    assert summary["checkpoint"]["window_turns"] == 2  # the length the agent ran, not the checkpoint's 8
    stops = [len(r["agent_call_steps"]) - 1 for r in records if r["stop"]]
    assert summary["stop_turns"] == {"window_turns": 2, "stops": len(stops), "first_window": sum(c < 2 for c in stops),
                                     "by_turn": [sum(c % 2 == 0 for c in stops), sum(c % 2 == 1 for c in stops)]}
    with pytest.raises(ConfigError, match="--window-turns 2 changes dialogue windows.*prompt_mode 'per_step'"):
        run_eval(eval_config(tiny_checkpoint, tiny_world, tmp_path / "p", window_turns=2), shard=Shard(0, 1))
    assert not (tmp_path / "p").exists()  # refused before anything was written
    with pytest.raises(ValueError, match="window_turns must be >= 1"):
        EvalConfig(window_turns=0)
    assert EvalConfig(window_turns=4).config_hash() != EvalConfig().config_hash()  # a measured field


def test_a_room_hint_policy_names_its_rooms_and_the_oracle_tells_them(reference_run, tiny_checkpoint, tiny_world, tmp_path):
    from adageovln.envs.world.house import ROOM_TYPES
    from adageovln.errors import ConfigError
    from adageovln.policy import AdaGeoVLNPolicy

    torch.manual_seed(0)
    AdaGeoVLNPolicy.from_preset("tiny", processor={"prompt_mode": "dialogue", "window_turns": 4,
                                                    "room_template": " You are in the {room}.",
                                                    "room_names": list(ROOM_TYPES)}).save_pretrained(tmp_path / "h")
    records = {}
    for name, oracle in (("named", False), ("told", True)):
        run_eval(eval_config(tmp_path / "h", tiny_world, tmp_path / name, num_episodes=2, room_oracle=oracle,
                             view_episodes=0), shard=Shard(0, 1))
        records[name] = read_records(rank_file(tmp_path / name, 0, 1))
    assert [r["room_accuracy"] for r in records["told"]] == [1.0, 1.0]
    assert all(0.0 <= r["room_accuracy"] <= 1.0 for r in records["named"])
    assert "room_accuracy" not in read_records(rank_file(reference_run[0], 0, 1))[0]  # a policy without hints
    with pytest.raises(ConfigError, match="--room-oracle tells a policy with room hints"):
        run_eval(eval_config(tiny_checkpoint, tiny_world, tmp_path / "plain", room_oracle=True), shard=Shard(0, 1))
    assert not (tmp_path / "plain").exists()
    assert EvalConfig(room_oracle=True).config_hash() != EvalConfig().config_hash()
    # a run recorded before the field existed hashes as it did
    assert "room_oracle" not in EvalConfig().measured_dict()


def test_the_oracle_tells_a_next_room_policy_the_room_its_route_enters_next(tiny_world, tmp_path):
    from adageovln.envs.world.house import ROOM_TYPES
    from adageovln.envs.world.subgoals import NextRoomOracle, route_waypoints
    from adageovln.evaluation.runner import make_env
    from adageovln.policy import AdaGeoVLNPolicy

    torch.manual_seed(0)
    AdaGeoVLNPolicy.from_preset("tiny", processor={"prompt_mode": "dialogue", "window_turns": 4,
                                                    "room_template": " Next: the {room}.", "room_source": "next",
                                                    "room_names": list(ROOM_TYPES)}).save_pretrained(tmp_path / "n")
    config = eval_config(tmp_path / "n", tiny_world, tmp_path / "told", num_episodes=2, room_oracle=True, view_episodes=0,
                         decoding="scores", stop_threshold=1.0)  # no STOP: every step a call
    run_eval(config, shard=Shard(0, 1))
    records = read_records(rank_file(tmp_path / "told", 0, 1))
    env, split_episodes, _ = make_env(config)
    episodes = {str(e.episode_id): e for e in split_episodes}
    for record in records:
        assert record["room_accuracy"] == 1.0
        episode = episodes[record["episode_id"]]
        env.reset(episode)
        oracle, expected, seen = NextRoomOracle(env.house, route_waypoints(env, episode)), [], 0
        for step in record["agent_call_steps"]:  # replayed over the recorded positions up to each call
            while seen <= step:
                oracle.see(record["positions"][seen])
                seen += 1
            expected.append(oracle.room())
        assert record["true_rooms"] == expected and len(expected) == record["steps"] > 1
    env.close()


def test_config_is_strict_and_the_hash_ignores_execution_fields(tmp_path):
    a = EvalConfig(output_dir="runs/a", threads=1, progress=False)
    assert a.config_hash() == EvalConfig(output_dir="runs/b").config_hash() != EvalConfig(budget="600K").config_hash()
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"retension": "ghost"}))
    with pytest.raises(KeyError, match="retention"):
        EvalConfig.load(path)
    with pytest.raises(ValueError, match="num_episodes"):
        EvalConfig(num_episodes=0)
    with pytest.raises(ValueError, match="episode_selection"):
        EvalConfig(episode_selection="last")
    with pytest.raises(ValueError, match="stop_threshold"):
        EvalConfig(stop_threshold=1.5)
    with pytest.raises(ValueError, match="stop_threshold needs decoding"):
        EvalConfig(stop_threshold=0.3, decoding="generate")
    assert EvalConfig(stop_threshold=0.3).config_hash() != EvalConfig().config_hash()  # a measured field
    assert math.isfinite(float(a.max_steps))
