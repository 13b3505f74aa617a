"""SFT samples of trajectories: per step (one sample per frame, JanusVLN style) or per dialogue
window (StreamVLN's streaming dialogue, every action of the window supervised in one pass).

Sample (trajectory j, frame t): one of the trajectory's instructions (drawn from (seed, position),
so the data a step reads depends only on its position), the history frames
`sample_history(t, N)` plus frame t, and the next k labels `step_labels[t : t + k]` (STOP past the
end). VLM pixels come from the frames through the policy processor; GFM features at the fusion
depths come from a `FeatureCache` or, without one, by streaming frames 0..t through the frozen GFM
(`AdaGeoVLNPolicy.geometry_features`, full retention, as the cache's `full` setting).

Window sample (trajectory j, window start s, a multiple of `window_frames` = W·k for W
`window_turns` and k actions per call): the instruction as above, memory frames
`sample_history(s, N)` (any earlier frames), then one turn per k-th frame s, s + k, ...,
s + (W − 1)·k (cut at the trajectory's end), each turn labelled with its frame's next k labels:
exactly what the dialogue-mode `Agent` shows the VLM over those steps, the frames between turns
streamed through the GFM only (`Agent.observe`), as the cache's features, computed over every
frame, assume. In a DAgger trajectory (the learner drove, `executed_actions` recorded) each
turn's answer shows the executed actions, as the Agent fed them back, and is supervised with the
teacher's labels (`Processor.answer_targets`).

With `subgoals` (a sub-goal target, a key of `SUBGOAL_FIELDS`: "rooms", "turns" or "distance"),
each example also carries its turns' sub-goal classes (the trajectories' per-frame `subgoal_rooms`,
`route_turns` or `goal_distance_bins`, `adageovln.envs.world.subgoals`) for the policy's sub-goal
head. With a policy whose processor writes room hints (`Processor.room_hints`), each example
carries its turns' rooms (`here_rooms`, the room the agent stands in at each frame, or with
`room_source` "next" `subgoal_rooms`, the room its route enters next), which the queries name and
the training supervises (`make_batch`'s `room_weight`).

A trajectory may carry `frame_weights` (one loss multiplier per frame, e.g. `mark-partings`' weight
on the frames where a path and its sibling part); SFT multiplies each turn's weight by its frame's.
With `weighted_only`, a trajectory that carries them keeps only its samples holding a frame whose
weight is not 1 (the windows around its parting): the rest of its windows teach nothing the plain
data does not, and cost as much. Trajectories without `frame_weights` keep every sample.
"""

from __future__ import annotations

import numpy as np
import torch

from adageovln.constants import ROOM_HINT_FIELDS, STOP, SUBGOAL_FIELDS
from adageovln.data.trajectories import Trajectories
from adageovln.errors import DatasetError
from adageovln.training.feature_cache import FeatureCache
from adageovln.training.frame_weights import read_frame_weights
from adageovln.training.geometry_clips import position_random


class StepSamples:
    def __init__(self, trajectories: Trajectories, policy, cache: FeatureCache | None = None, seed: int = 0,
                 subgoals: str | None = None, weighted_only: bool = False) -> None:
        self.trajectories = trajectories
        self.policy = policy
        self.processor = policy.processor
        self.cache = cache
        self.seed = seed
        self.depths = policy.fusion.config.depths
        if cache is not None:
            missing = [d for d in self.depths if d not in cache.config.depths]
            if missing:
                raise ValueError(f"feature cache {cache.folder} lacks depths {missing} that the fusion reads; rebuild it with them")
            absent = [e.id for e in trajectories.entries if e.id not in cache]
            if absent and self.depths:
                raise ValueError(f"feature cache {cache.folder} lacks {len(absent)} trajectories (e.g. {absent[0]}); extend it")
            if tuple(cache.config.image_size) != tuple(self.processor.config.gfm_image_size):
                raise ValueError(
                    f"feature cache {cache.folder} was computed at {cache.config.image_size}, the policy's GFM input is "
                    f"{self.processor.config.gfm_image_size}"
                )
        self.labels = [e.step_labels() for e in trajectories.entries]
        self.subgoals = None
        if subgoals is not None:
            self.subgoals = _per_frame(trajectories, SUBGOAL_FIELDS[subgoals], "train without --subgoal-weight")
        self.rooms = None
        if self.processor.room_hints:
            rooms_field = ROOM_HINT_FIELDS[self.processor.config.room_source]
            self.rooms = _per_frame(trajectories, rooms_field, "use a policy without room hints")
            if any(r < 0 for rooms in self.rooms for r in rooms):
                raise DatasetError(f"{trajectories.root}: a frame has no room ({rooms_field} -1), but the room "
                                   "hints name one at every turn: use a policy without room hints for houses without rooms")
        self.executed = [None if e.extra.get("executed_actions") is None else [int(a) for a in e.extra["executed_actions"]]
                         for e in trajectories.entries]
        self.frame_weights = [read_frame_weights(e) for e in trajectories.entries]
        self.dialogue = self.processor.config.prompt_mode == "dialogue"
        stride = self.processor.config.window_frames if self.dialogue else 1
        self.index = [(j, t) for j, e in enumerate(trajectories.entries) for t in range(0, e.num_frames, stride)]
        if weighted_only:
            self.index = [(j, t) for i, (j, t) in enumerate(self.index)
                          if self.frame_weights[j] is None or any(w != 1.0 for w in self.turn_frame_weights(i))]

    def __len__(self) -> int:
        return len(self.index)

    def actions(self, index: int) -> list[int]:
        """The k labels of sample `index`'s first turn (its only turn per step)."""
        return self.turns(index)[0]

    def turns(self, index: int) -> list[list[int]]:
        """The k labels of each turn of sample `index` (one turn per step sample): the labels of
        the turn's frame and the k - 1 after it, STOP past the trajectory's end."""
        j, frames = self.turn_frames(index)
        return [_chunk(self.labels[j], f, self.processor.config.actions_per_call) for f in frames]

    def answers(self, index: int) -> list[list[int]]:
        """The actions each turn of sample `index` shows as its answer: the executed ones of a
        DAgger trajectory in dialogue mode, else the labels (`turns`)."""
        j, frames = self.turn_frames(index)
        executed = self.executed[j]
        if not self.dialogue or executed is None:
            return self.turns(index)
        return [_chunk(executed, f, self.processor.config.actions_per_call) for f in frames]

    def turn_frames(self, index: int) -> tuple[int, list[int]]:
        """(trajectory entry index, the frame of each turn) of sample `index`: its start frame,
        and in dialogue mode every k-th frame after it inside the window (k = actions_per_call)."""
        j, t = self.index[index]
        if not self.dialogue:
            return j, [t]
        c = self.processor.config
        return j, list(range(t, min(t + c.window_frames, len(self.labels[j])), c.actions_per_call))

    def turn_frame_weights(self, index: int) -> list[float]:
        """The `frame_weights` entry of each turn's frame of sample `index` (1 where a trajectory has none)."""
        j, frames = self.turn_frames(index)
        weights = self.frame_weights[j]
        return [1.0] * len(frames) if weights is None else [weights[f] for f in frames]

    def instruction(self, index: int, position: int) -> str:
        """The instruction sample `index` shows at data `position` (one of its trajectory's, drawn from (seed, position))."""
        instructions = self.trajectories.entry(self.index[index][0]).instructions
        return instructions[int(position_random(self.seed, position, "instruction") * len(instructions))]

    def example(self, index: int, position: int) -> dict:
        """One example for `AdaGeoVLNPolicy.make_batch`."""
        from adageovln.policy.processor import sample_history

        j, t = self.index[index]
        entry = self.trajectories.entry(j)
        instruction = self.instruction(index, position)
        history = sample_history(t, self.processor.config.num_history)
        turns = self.turns(index)
        turn_frames = self.turn_frames(index)[1]
        frames = [*history, *turn_frames]
        rgb = self.trajectories.rgb(j, frames)
        prepared = [self.processor.preprocess(np.ascontiguousarray(r)) for r in rgb]
        pixels = torch.cat([p[1] for p in prepared])
        if not self.depths:
            geometry: dict[int, torch.Tensor] = {}
        elif self.cache is not None:
            geometry = self.cache.features(entry.id, frames)
        else:
            stream_frames = [self.processor.preprocess(np.ascontiguousarray(r))[0]
                             for r in self.trajectories.rgb(j, list(range(frames[-1] + 1)))]
            features = self.policy.geometry_features(torch.stack(stream_frames))
            geometry = {d: features[d][frames] for d in self.depths}
        example = {"instruction": instruction, "num_history": len(history), "start_step": t, "pixel_values": pixels,
                   "geometry": geometry}
        if self.subgoals is not None:  # -1 (no room, no direction) is no target
            example["subgoals"] = [self.subgoals[j][f] if self.subgoals[j][f] >= 0 else -100 for f in turn_frames]
        if self.rooms is not None:
            example["rooms"] = [self.rooms[j][f] for f in turn_frames]
        if self.dialogue:
            example["turns"] = turns
            answers = self.answers(index)
            if answers != turns:
                example["answers"] = answers
        else:
            example["actions"] = turns[0]
        return example


def _chunk(actions: list[int], frame: int, k: int) -> list[int]:
    """The k actions from `frame` on (STOP past the end): one turn's answer."""
    return [actions[i] if i < len(actions) else STOP for i in range(frame, frame + k)]


def _per_frame(trajectories: Trajectories, field: str, otherwise: str) -> list[list[int]]:
    """Each trajectory's per-frame int `field` (a `SUBGOAL_FIELDS` value); a clear error naming the
    fix (and `otherwise`) when a trajectory lacks it."""
    lacking = [e.id for e in trajectories.entries if len(e.extra.get(field, ())) != e.num_frames]
    if lacking:
        raise DatasetError(f"{trajectories.root}: {len(lacking)} trajectories (e.g. {lacking[0]}) have no per-frame "
                           f"{field}; collect them again with this version (collect-trajectories writes them in "
                           f"the built-in world), add them with relabel-stop, or {otherwise}")
    return [[int(r) for r in e.extra[field]] for e in trajectories.entries]


def subgoal_target_of(policy, trajectories: Trajectories) -> str | None:
    """The target of `policy`'s sub-goal head when every trajectory of `trajectories` carries it
    (the held-out scorers then score the head too, `StepSamples(..., subgoals=...)`), else None."""
    if policy.subgoal_head is None:
        return None
    target = policy.config.subgoal_target
    return target if all(SUBGOAL_FIELDS[target] in e.extra for e in trajectories.entries) else None


class ConcatSamples:
    """Several `StepSamples` (e.g. R2R, RxR and DAgger trajectories, each with its own feature
    cache) as one index space: part 0's samples first, then part 1's, and so on."""

    def __init__(self, parts: list[StepSamples]) -> None:
        if not parts:
            raise ValueError("ConcatSamples needs at least one StepSamples")
        self.parts = parts
        self.starts = np.cumsum([0] + [len(p) for p in parts])
        self.entry_starts = np.cumsum([0] + [len(p.trajectories.entries) for p in parts])

    @property
    def entries(self) -> list:
        """Every part's trajectory entries, part 0's first (the index space of `turn_frames`)."""
        return [e for p in self.parts for e in p.trajectories.entries]

    def __len__(self) -> int:
        return int(self.starts[-1])

    def _part(self, index: int) -> int:
        if not 0 <= index < len(self):
            raise IndexError(f"sample {index} outside [0, {len(self)})")
        return int(np.searchsorted(self.starts, index, side="right")) - 1

    def _locate(self, index: int) -> tuple[StepSamples, int]:
        part = self._part(index)
        return self.parts[part], index - int(self.starts[part])

    def actions(self, index: int) -> list[int]:
        samples, local = self._locate(index)
        return samples.actions(local)

    def turns(self, index: int) -> list[list[int]]:
        samples, local = self._locate(index)
        return samples.turns(local)

    def answers(self, index: int) -> list[list[int]]:
        samples, local = self._locate(index)
        return samples.answers(local)

    def turn_frame_weights(self, index: int) -> list[float]:
        samples, local = self._locate(index)
        return samples.turn_frame_weights(local)

    def turn_frames(self, index: int) -> tuple[int, list[int]]:
        """(entry index in `entries`, the frame of each turn) of sample `index`."""
        part = self._part(index)
        j, frames = self.parts[part].turn_frames(index - int(self.starts[part]))
        return int(self.entry_starts[part]) + j, frames

    def example(self, index: int, position: int) -> dict:
        samples, local = self._locate(index)
        return samples.example(local, position)
