"""The language control: each episode reads another path's instruction, chosen from the split alone."""

from __future__ import annotations

import pytest

from adageovln.data.episodes import Episode
from adageovln.errors import DatasetError
from adageovln.evaluation.instructions import other_path_sources, with_instructions


def _episode(eid: str, path: str, scene: str) -> Episode:
    return Episode(episode_id=eid, trajectory_id=path, scene_id=scene, start_position=(0.0, 0.0, 0.0),
                   start_rotation=(0.0, 0.0, 0.0, 1.0), goal_position=(1.0, 0.0, 0.0), goal_radius=3.0,
                   reference_path=[(0.0, 0.0, 0.0), (1.0, 0.0, 0.0)], instruction_text=f"text of {eid}",
                   instruction={"instruction_text": f"text of {eid}"})


# house A: paths 1 (episodes a1, a2), 2 (a3), 3 (a4, a5); house B: one path 7 (b1, b2)
SPLIT = [_episode("a1", "1", "A"), _episode("a2", "1", "A"), _episode("a3", "2", "A"), _episode("a4", "3", "A"),
         _episode("a5", "3", "A"), _episode("b1", "7", "B"), _episode("b2", "7", "B")]


def test_each_episode_reads_the_next_path_of_its_house_at_the_same_rank():
    donors = {k: v.episode_id for k, v in other_path_sources(SPLIT).items()}
    assert donors == {"a1": "a3", "a2": "a3",  # path 2 has one instruction: its first
                      "a3": "a4",
                      "a4": "a1", "a5": "a2",  # cyclic, same rank
                      "b1": "a1", "b2": "a2"}  # a house with one path: the next house's first path
    sources = other_path_sources(SPLIT)
    assert all(sources[e.episode_id].trajectory_id != e.trajectory_id for e in SPLIT)


def test_the_choice_depends_on_the_split_not_on_the_plan():
    planned = [SPLIT[4], SPLIT[0]]
    swapped = with_instructions(planned, list(reversed(SPLIT)), "other_path")
    assert [e.episode_id for e in swapped] == ["a5", "a1"]  # order and identity kept
    assert [e.instruction_text for e in swapped] == ["text of a2", "text of a3"]
    assert [e.info["instruction_from"] for e in swapped] == ["a2", "a3"]
    assert [(e.goal_position, e.start_position) for e in swapped] == [(e.goal_position, e.start_position) for e in planned]
    assert with_instructions(planned, SPLIT, "own") == planned
    assert SPLIT[4].instruction_text == "text of a5"  # the split's episodes are not changed


def test_bad_sources_are_refused():
    with pytest.raises(DatasetError, match="at least two paths"):
        other_path_sources([_episode("x1", "1", "A"), _episode("x2", "1", "A")])
    with pytest.raises(ValueError, match="instruction source must be one of"):
        with_instructions(SPLIT, SPLIT, "shuffled")


def test_an_eval_run_reads_the_other_instructions(tiny_checkpoint, tiny_world, tmp_path):
    from eval_support import eval_config

    from adageovln.evaluation.config import EvalConfig
    from adageovln.evaluation.results import read_records
    from adageovln.evaluation.runner import Shard, run_eval

    own = eval_config(tiny_checkpoint, tiny_world, tmp_path / "own", max_steps=3)
    other = eval_config(tiny_checkpoint, tiny_world, tmp_path / "other", max_steps=3, instruction="other_path")
    assert own.config_hash() != other.config_hash()  # a measured field
    for config in (own, other):
        run_eval(config, shard=Shard(0, 1))
    a = {r["episode_id"]: r for r in read_records(tmp_path / "own" / "episodes.jsonl")}
    b = {r["episode_id"]: r for r in read_records(tmp_path / "other" / "episodes.jsonl")}
    assert set(a) == set(b) and len(a) == 3
    for eid, record in b.items():
        donor = record["instruction_from"]
        assert donor != eid and record["instruction"] == a[donor]["instruction"] != a[eid]["instruction"]
        assert "instruction_from" not in a[eid]
        assert record["goal"] == a[eid]["goal"]
    with pytest.raises(ValueError, match="EvalConfig.instruction must be one of"):
        EvalConfig(instruction="none")
