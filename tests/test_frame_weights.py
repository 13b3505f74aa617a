import numpy as np
import pytest

from adageovln.data.trajectories import Trajectories, TrajectoryWriter
from adageovln.errors import DatasetError, RunFolderError
from adageovln.training.frame_weights import TURNS, label_changes, mark_label_changes, read_frame_weights

F, L, R, S = 1, 2, 3, 0  # MOVE_FORWARD, TURN_LEFT, TURN_RIGHT, STOP


def test_label_changes_finds_the_ends_of_long_enough_runs():
    labels = [L, L, L, F, F, R, F, F, F, S]
    assert label_changes(labels) == [3, 5, 6, 9]  # every change
    assert label_changes(labels, min_run=2) == [3, 5, 9]  # the single R is too short a run
    assert label_changes(labels, min_run=3) == [3, 9]
    assert label_changes(labels, after=TURNS) == [3, 6]  # only the ends of turn runs
    assert label_changes(labels, min_run=2, after=TURNS) == [3]
    assert label_changes([F, F, F]) == [] and label_changes([]) == []
    with pytest.raises(ValueError, match="min_run >= 1"):
        label_changes(labels, min_run=0)


def _root(path, trajectories):
    writer = TrajectoryWriter(path)
    for name, labels in trajectories.items():
        actions = [-1, *labels[:-1]]  # step_labels() = actions[1:] + [STOP]
        frames = [np.full((4, 4, 3), i, dtype=np.uint8) for i in range(len(actions))]
        writer.add(name, [f"go to the {name}"], actions, frames)
    return path


def test_mark_label_changes_weights_the_turn_ends_and_keeps_the_rest(tmp_path):
    root = _root(tmp_path / "src", {"a": [L, L, L, F, F, R, F, S], "b": [F, F, F, S]})
    result = mark_label_changes([root], tmp_path / "w", weight=8.0, min_run=2, span=2, after_turns=True)
    marked = Trajectories(tmp_path / "w" / "src")
    a, b = marked.entry("a"), marked.entry("b")
    assert read_frame_weights(a) == [1, 1, 1, 8, 8, 1, 1, 1]  # the end of the L run (frame 3) and the one after it
    assert read_frame_weights(b) is None  # no turn run ends there: the entry is unchanged
    assert result == {"trajectories": 1, "frames": 2}
    assert a.actions == Trajectories(root).entry("a").actions
    assert np.array_equal(marked.rgb("a", [5])[0], Trajectories(root).rgb("a", [5])[0])  # the same frames, linked

    # weights multiply: marking the marked root again with every change
    mark_label_changes([tmp_path / "w" / "src"], tmp_path / "w2", weight=2.0)
    assert read_frame_weights(Trajectories(tmp_path / "w2" / "src").entry("a")) == [1, 1, 1, 16, 8, 2, 2, 2]


def test_mark_label_changes_refuses_bad_input(tmp_path):
    root = _root(tmp_path / "src", {"a": [F, F, S]})
    with pytest.raises(DatasetError, match="lower --min-run"):
        mark_label_changes([root], tmp_path / "w", weight=2.0, min_run=3)
    with pytest.raises(ValueError, match="weight > 0"):
        mark_label_changes([root], tmp_path / "w", weight=0.0)
    with pytest.raises(RunFolderError, match="source root itself"):
        mark_label_changes([root], tmp_path, weight=2.0)


def test_mark_label_changes_command(tmp_path, capsys):
    from adageovln.cli import main

    root = _root(tmp_path / "src", {"a": [R, R, F, F, S]})
    assert main(["mark-label-changes", "--data", str(root), "--weight", "4", "--min-run", "2", "--after-turns",
                 "--out", str(tmp_path / "w")]) == 0
    assert "1 frames of 1 trajectories weighted x4" in capsys.readouterr().out
    assert read_frame_weights(Trajectories(tmp_path / "w" / "src").entry("a")) == [1, 1, 4, 1, 1]
    assert main(["mark-label-changes", "--data", str(root), "--weight", "4", "--span", "0",
                 "--out", str(tmp_path / "x")]) == 2  # one clear error, not a traceback
    assert "--weight/--span/--min-run" in capsys.readouterr().err
