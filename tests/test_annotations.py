"""annotations.json (StreamVLN / JanusVLN layout) and the trajectory store: round trips and errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from adageovln.data.annotations import Annotation, read_annotations, write_annotations
from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.data.trajectories import DEPTH_UNIT, FrameCameras, Trajectories, TrajectoryWriter


def test_round_trip_keeps_every_field_and_the_leading_minus_one(tmp_path):
    entries = [
        Annotation("a", "images/scene_r2r_000001", ["Go to the sofa."], [-1, 1, 1, 2, 3]),
        Annotation("b", "images/scene_r2r_000002", ["Turn left.", "Turn to your left."], [-1, 2],
                   extra={"executed_actions": [1, 2], "final_label": 2}),
    ]
    write_annotations(tmp_path, entries)
    raw = json.loads((tmp_path / "annotations.json").read_text())
    assert raw[0] == {"id": "a", "video": "images/scene_r2r_000001", "instructions": ["Go to the sofa."], "actions": [-1, 1, 1, 2, 3]}
    back = read_annotations(tmp_path)
    assert back == entries
    assert back[0].step_labels() == [1, 1, 2, 3, 0]  # StreamVLN: actions[1:] + [STOP]
    assert back[1].step_labels() == [2, 2]  # a DAgger cut-off keeps its teacher's last label
    assert back[0].num_frames == 5


def test_public_streamvln_entry_with_jpg_frames_is_read_as_is(tmp_path):
    record = {"id": 7, "video": "images/17DRP5sb8fy_r2r_000007", "instructions": "Walk forward and stop.",
              "actions": [-1, 1, 1, 0]}
    (tmp_path / "annotations.json").write_text(json.dumps([record]))
    folder = tmp_path / record["video"] / "rgb"
    folder.mkdir(parents=True)
    for i in range(4):
        Image.fromarray(np.full((6, 8, 3), 40 * i, np.uint8)).save(folder / f"{i:03d}.jpg")
    data = Trajectories(tmp_path)
    entry = data.entry("7")
    assert entry.instructions == ["Walk forward and stop."] and entry.actions == [-1, 1, 1, 0]
    frames = data.rgb("7")
    assert len(frames) == 4 and frames[2].shape == (6, 8, 3) and abs(int(frames[2].mean()) - 80) <= 2


@pytest.mark.parametrize(
    "record, message",
    [
        ({"id": "x", "video": "v", "instructions": ["a"]}, "lacks 'actions'"),
        ({"id": "x", "video": "v", "instructions": ["a"], "actions": [1, 2]}, "starting with -1"),
        ({"id": "x", "video": "v", "instructions": ["a"], "actions": [-1, 5]}, "not Habitat ids"),
        ({"id": "x", "video": "v", "instructions": [], "actions": [-1]}, "non-empty list"),
    ],
)
def test_malformed_entries_name_the_entry_and_the_problem(tmp_path, record, message):
    (tmp_path / "annotations.json").write_text(json.dumps([record]))
    with pytest.raises(ValueError, match=message):
        read_annotations(tmp_path)


def test_duplicate_ids_and_non_list_files_are_errors(tmp_path):
    rec = {"id": "x", "video": "v", "instructions": ["a"], "actions": [-1]}
    (tmp_path / "annotations.json").write_text(json.dumps([rec, rec]))
    with pytest.raises(ValueError, match="duplicate trajectory ids"):
        read_annotations(tmp_path)
    (tmp_path / "annotations.json").write_text(json.dumps({"episodes": []}))
    with pytest.raises(ValueError, match="expected a JSON list"):
        read_annotations(tmp_path)
    with pytest.raises(FileNotFoundError, match="annotations.json"):
        read_annotations(tmp_path / "missing")


def test_writer_round_trips_frames_depth_and_cameras(tmp_path):
    rng = np.random.default_rng(0)
    rgb = [rng.integers(0, 256, (10, 12, 3), dtype=np.uint8) for _ in range(3)]
    depth = [rng.uniform(0.2, 9.0, (10, 12)).astype(np.float32) for _ in range(3)]
    depth[1][0, 0] = np.nan  # invalid pixels are stored as 0
    cams = FrameCameras(np.tile(np.eye(3), (3, 1, 1)), rng.normal(size=(3, 3, 4)))
    writer = TrajectoryWriter(tmp_path)
    writer.add("t0", ["Go."], [-1, 1, 2], rgb, depth, cams, extra={"scene_id": "world/x"})
    data = Trajectories(tmp_path)
    assert data.entry("t0").extra == {"scene_id": "world/x"}
    assert all(np.array_equal(a, b) for a, b in zip(data.rgb("t0"), rgb))  # PNG is lossless
    back = data.depth("t0")
    assert back[1][0, 0] == 0.0
    assert np.allclose(back[0], depth[0], atol=DEPTH_UNIT)
    assert np.allclose(data.cameras("t0").extrinsics, cams.extrinsics)
    assert data.has_geometry("t0")


def test_writer_resumes_and_rejects_inconsistent_trajectories(tmp_path):
    write_synthetic(tmp_path, num_trajectories=2, frames=3, size=16)
    writer = TrajectoryWriter(tmp_path)  # a second session sees what the first wrote
    assert writer.has("synthetic_0_000") and writer.has("synthetic_0_001")
    with pytest.raises(ValueError, match="already in"):
        writer.add("synthetic_0_000", ["x"], [-1], [np.zeros((4, 4, 3), np.uint8)])
    with pytest.raises(ValueError, match="2 frames for 3 actions"):
        writer.add("new", ["x"], [-1, 1, 1], [np.zeros((4, 4, 3), np.uint8)] * 2)
    assert not (tmp_path / "images" / "new").exists()


def test_frame_count_must_match_the_actions(tmp_path):
    write_synthetic(tmp_path, num_trajectories=1, frames=4, size=16, geometry=False)
    data = Trajectories(tmp_path)
    frame = max((tmp_path / "images" / "synthetic_0_000" / "rgb").iterdir())
    frame.unlink()
    with pytest.raises(ValueError, match="holds 3 rgb frames but its actions imply 4"):
        data.rgb("synthetic_0_000")
