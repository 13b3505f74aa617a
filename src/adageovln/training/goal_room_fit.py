"""Write a `policy.goal_room.GoalRoomWords` for the built-in world and check it on a split's episodes.

- `world_goal_room_words()`: the world's room vocabulary (`envs.world.instructions.ROOM_NAMES`:
  every phrase its instructions name a room type with), its classes in `ROOM_TYPES` order, the
  order of the policy's `here` sub-goal head.
- `goal_room_report(words, sources, dataset, split)`: on the episodes of a split of world builds,
  how often the room the instruction names last is the type of the room the goal stands in (the
  house's `room_at`), beside the most common goal room type's share (the trivial baseline) and how
  many instructions name no room.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

from adageovln.data.episodes import load_episodes
from adageovln.errors import DatasetError
from adageovln.policy.goal_room import GoalRoomWords


def world_goal_room_words() -> GoalRoomWords:
    """The built-in world's room phrases, one class per `ROOM_TYPES` entry."""
    from adageovln.envs.world.house import ROOM_TYPES
    from adageovln.envs.world.instructions import ROOM_NAMES

    names = {phrase: ROOM_TYPES.index(room) for room, phrases in ROOM_NAMES.items() for phrase in phrases}
    return GoalRoomWords(list(ROOM_TYPES), names, {"vocabulary": "adageovln.envs.world.instructions.ROOM_NAMES"})


def goal_room_report(words: GoalRoomWords, sources, dataset: str = "r2r", split: str = "train") -> dict[str, Any]:
    """`words` on every episode of (`dataset`, `split`) under each world build in `sources`: the
    share whose last named room is the goal room's type (`accuracy`), the share naming none
    (`unnamed`), and the share of the most common goal room type (`majority`)."""
    from adageovln.envs.world.scenes import SceneStore
    from adageovln.evaluation.world_data import ensure_world_split

    truth, said = [], []
    for source in sources:
        store = SceneStore(ensure_world_split(dataset, split, source, progress=False).scenes_dir)
        for episode in load_episodes(source, dataset, split):
            house = store.house(episode.scene_id)
            room = house.room_at(float(episode.goal_position[0]), float(episode.goal_position[2]))
            if room < 0:
                continue  # a goal in no room (a doorway) has no type to name
            truth.append(words.classes.index(house.rooms[room].type))
            said.append(words.room(episode.instruction_text))
    if not truth:
        raise DatasetError(f"{dataset} {split} of {[str(s) for s in sources]} has no episode whose goal lies in a room")
    n = len(truth)
    return {"sources": [str(s) for s in sources], "dataset": dataset, "split": split, "episodes": n,
            "accuracy": sum(t == s for t, s in zip(truth, said, strict=True)) / n,
            "unnamed": sum(s is None for s in said) / n,
            "majority": Counter(truth).most_common(1)[0][1] / n}
