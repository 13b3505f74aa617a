"""The streaming agent: one object per episode that turns observations into actions.

One step (`act`):

1. GFM: `GeometryStream.step(frame)` runs the aggregator on the new frame with global attention
   over the retained GFM-KV memory, then the retention policy selects what frame t+1 will see.
   The retention policy reads the relevance encoder u = Φ_11(Group2x2(RMSNorm(G¹¹))) of this
   policy's fusion (navigation retention), the confidences and its own descriptors. Φ_11 runs
   once per step: the fusion Δ of the frame reuses the u computed for retention.
2. Feature buffer: G at the fusion depths of frame t, on CPU, frame-aligned (index = step);
   `features[t][depth]: [grid_h · grid_w, 2C]` in the GFM's dtype.
3. Prompt (`ProcessorConfig.prompt_mode`): `per_step`, instruction + up to N uniformly sampled
   history frames + the current frame; or `dialogue`, one turn (the current frame, then the
   answer) on top of the VLM KV/recurrent cache of the window so far, the window (instruction +
   up to N memory frames) re-prefilled every `window_turns` steps. The actions chosen at a turn
   are fed back as its answer before the next turn, exactly as training teacher-forces them.
4. VLM with fusion: Δ of each frame's own geometry at its image tokens, then the actions.

With `reuse_history=True` (default) what does not change between steps is computed once: the
ViT embedding and the fusion Δ of each frame (cached per frame index) and the KV/recurrent cache
of the frame-independent prompt prefix (system + task text, once per episode; in dialogue mode
the window's cache). With False every step re-encodes every prompt frame and the whole prompt
(per-step) or the whole window so far (dialogue), as JanusVLN does. Both give the same
actions (up to floating-point reordering). Step stats split latency into GFM / retention / VLM.

A policy without geometry fusion (the `none` mapping) never runs its GFM: the agent is the plain
VLM, its steps report zero GFM latency and zero GFM-KV bytes.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from adageovln.constants import FUSION_DEPTHS, MOVE_FORWARD, STOP
from adageovln.memory import build_retention
from adageovln.policy.goal_detector import GoalDetectorRule
from adageovln.policy.goal_room import GoalRoomRule, check_goal_room_head
from adageovln.policy.modeling import AdaGeoVLNPolicy
from adageovln.policy.odometry import DeadReckoning, MeasuredOdometry
from adageovln.policy.processor import sample_history, window_start
from adageovln.policy.route_distance import RouteDistanceModel


@dataclass
class StepStats:
    """What one `act` call cost. Latencies in seconds; `kv_bytes` = retained GFM-KV K+V bytes
    after this step's selection; `prompt_tokens` = VLM prompt length."""

    step: int
    actions: list[int]
    latency_gfm_s: float
    latency_retention_s: float
    latency_vlm_s: float
    kv_bytes: int
    prompt_tokens: int
    history_frames: int
    vlm_forward_passes: int

    def to_dict(self) -> dict:
        return asdict(self)


class Agent:
    """Streaming AdaGeoVLN agent.

    `retention`: a retention policy name for `adageovln.memory.build_retention` (`full`,
    `start_recent`, `infinite`, `ghost`, `navigation`, ...) with `retention_kwargs`; the
    `navigation` policy gets this policy's relevance encoder unless one is given.
    `decoding`: "scores" (action-vocabulary scoring) or "generate" (free text + parser).
    `stop_threshold`: a decision rule beside the paper's argmax, None by default. With it a call
    answers STOP alone exactly when the probability of STOP's first token (softmax over the
    actions' distinct first tokens) is at least this value, and otherwise the best of the other
    actions (STOP is ruled out of the scoring); `math.inf` never stops (what `eval
    --stop-threshold inf` records for `stop-rules`). Tune it on a validation split: a policy can
    rank STOP high near the goal without it ever winning the argmax, or win it too early. Needs
    decoding "scores".
    `stop_after_forward`: a second decision rule beside the argmax, 0 (off) by default: STOP is
    ruled out of the scoring until this many MOVE_FORWARD actions were taken in the episode (the
    agent's own odometry, known on a robot too); from then on the argmax (or
    `stop_threshold`) decides as before. Needs decoding "scores".
    `turn_when_blocked`: a third rule beside the argmax, off by default: a call whose frame equals
    the frame before the last action, a MOVE_FORWARD (the agent bumped into something and did not
    move; the simulator renders the same view), may not answer MOVE_FORWARD first. Without it such a
    state repeats itself: the same view, the same answer. Needs decoding "scores". Where the frames
    come with measured positions (`act(..., position=)`, a robot's odometry), a MOVE_FORWARD that
    moved less than `policy.odometry.BLOCKED_FRACTION` of a step was blocked instead.
    `route_distance`: a fourth rule beside the argmax, None (off) by default: a
    `policy.route_distance.RouteDistanceModel`; at `reset` it predicts from the instruction how far
    the route goes (its path length, or the straight line from start to goal: the model's
    `target`), and a call answers STOP by itself once the agent's own odometry of the same kind
    (`odometry`, a `DeadReckoning` of the executed actions, a MOVE_FORWARD after which the frame
    did not change did not move it; or, where every frame of the episode comes with its measured
    position, a `MeasuredOdometry` of those) reaches `route_distance_factor` × that distance
    (`route_budget_m`). Before then the argmax (and the other rules) decide as before; with
    `stop_threshold=math.inf` this is the only STOP.
    `goal_room`: a fifth rule beside the argmax, None (off) by default: a
    `policy.goal_room.GoalRoomRule`, for a policy whose sub-goal head predicts the type of the room
    it stands in (`subgoal_target` "here"). At `reset` its words name the goal's room type
    (`goal_room_class`, the room the instruction names last; None: the rule never fires in this
    episode), and a call answers STOP by itself once the head has given that type at least the
    rule's `threshold` at each of the last `calls` calls (`goal_room_run` counts them), and the
    odometry of the `route_distance` model's kind has reached the rule's `after` × the distance the
    model predicts (`route_predicted_m`; `after` 0 needs no model).
    `goal_detector`: a sixth rule beside the argmax, None (off) by default: a
    `policy.goal_detector.GoalDetectorRule`. At `reset` the instruction's last stop clause names the
    goal's landmark (`GoalDetector.goal_phrase`; None: the rule never fires in this episode) and its
    last room name the goal's room type (`GoalDetector.goal_room`); at every call the detector reads
    the call's frame and gives P(that landmark in view up close) and P(standing in that room type),
    kept per call in `goal_detector_p` and `goal_detector_room_p`, and the call answers STOP by
    itself once the rule's score (the first, times the second `with_room`) has reached its
    `threshold` at the last `calls` calls. Whichever rule fires first STOPs.
    """

    def __init__(
        self,
        policy: AdaGeoVLNPolicy,
        retention: str = "full",
        retention_kwargs: dict | None = None,
        *,
        reuse_history: bool = True,
        decoding: str = "scores",
        stop_threshold: float | None = None,
        stop_after_forward: int = 0,
        turn_when_blocked: bool = False,
        route_distance: RouteDistanceModel | None = None,
        route_distance_factor: float = 1.0,
        goal_room: GoalRoomRule | None = None,
        goal_detector: GoalDetectorRule | None = None,
    ) -> None:
        from adageovln.geometry import GeometryStream

        if policy.gfm is None and policy.fusion.config.depths:
            raise ValueError(
                f"the Agent needs a GFM for a policy whose fusion reads depths {list(policy.fusion.config.depths)}; "
                "build it with a gfm, gfm_path or build_gfm=True"
            )
        if stop_threshold is not None and not (0.0 < stop_threshold <= 1.0 or stop_threshold == math.inf):
            raise ValueError(f"stop_threshold must be in (0, 1], inf (never STOP) or None (argmax), got {stop_threshold}")
        if stop_after_forward < 0:
            raise ValueError(f"stop_after_forward must be >= 0 (0: off), got {stop_after_forward}")
        if not (route_distance_factor > 0 and math.isfinite(route_distance_factor)):
            raise ValueError(f"route_distance_factor must be a positive number, got {route_distance_factor}")
        if goal_room is not None:
            check_goal_room_head(policy, goal_room)
            if goal_room.after > 0 and route_distance is None:
                raise ValueError(f"the goal-room rule's after={goal_room.after:g} is a fraction of the predicted route "
                                 "distance: it needs a route_distance model (or after=0)")
        rules = {"stop_threshold": stop_threshold is not None, "stop_after_forward": stop_after_forward > 0,
                 "turn_when_blocked": turn_when_blocked}
        for name, on in rules.items():  # each rules actions out of the scoring
            if on and decoding != "scores":
                raise ValueError(f"{name} needs decoding='scores', got decoding={decoding!r}")
        if policy.processor.config.prompt_mode == "dialogue" and decoding != "scores":
            raise ValueError("a dialogue-mode policy feeds its chosen actions back as the answer; use decoding='scores'")
        self.stop_threshold = stop_threshold
        self.stop_after_forward = stop_after_forward
        self.turn_when_blocked = turn_when_blocked
        self.route_distance = route_distance
        self.route_distance_factor = route_distance_factor
        self.goal_room = goal_room
        self.goal_detector = goal_detector
        self._track_frames = turn_when_blocked or route_distance is not None  # compare each frame with the last
        self.policy = policy.eval()
        self.processor = policy.processor
        self.reuse_history = reuse_history
        self.decoding = decoding
        self.fusion_depths = policy.fusion.config.depths
        # A policy without fusion never streams its GFM: no stream, no memory, no retention.
        self.retention = None
        self.stream = None
        self._shared_phi = None  # the relevance encoder whose Φ output the fusion Δ reuses
        if self.fusion_depths:
            kwargs = dict(retention_kwargs or {})
            if retention.startswith("navigation") and "relevance_encoder" not in kwargs:
                gh, gw = self.processor.config.vlm_grid
                self._shared_phi = policy.fusion.relevance_encoder(gh, gw, keep_last=True)
                kwargs["relevance_encoder"] = self._shared_phi
            self.retention = build_retention(retention, **kwargs)
            depths = tuple(sorted(set(FUSION_DEPTHS) | set(self.retention.needs_depths)))
            # heads=(): the stream adds the heads the retention policy reads (its `needs`)
            self.stream = GeometryStream(policy.gfm, retention=self.retention, depths=depths, heads=())
        self.instruction: str | None = None
        self.stats: list[StepStats] = []
        self.decisions: list = []

    @property
    def memory(self):
        """The GFM-KV memory of the episode (`memory.store`), None for a policy without fusion."""
        return None if self.stream is None else self.stream.memory

    @property
    def last_stats(self) -> StepStats | None:
        return self.stats[-1] if self.stats else None

    @torch.no_grad()
    def segment_embeddings(self, instruction: str) -> torch.Tensor:
        """`[J, D]` float32: per instruction segment (`split_instruction`; the whole instruction if it
        finds none), the L2-normalised mean of the segment's VLM input embeddings."""
        from adageovln.memory.segmentation import split_instruction

        segments = [s for s in split_instruction(instruction) if str(s).strip()] or [instruction]
        rows = []
        for segment in segments:
            ids = self.processor.segment_token_ids(str(segment))
            mean = self.policy.embed_tokens(torch.tensor(ids)).float().mean(0)
            rows.append(torch.nn.functional.normalize(mean, dim=0))
        return torch.stack(rows)

    def reset(self, instruction: str, episode_info: dict | None = None) -> None:
        """Start an episode: clear every per-episode state, embed the instruction segments."""
        if not isinstance(instruction, str) or not instruction.strip():
            raise ValueError("Agent.reset: the instruction must be a non-empty string")
        self.instruction = instruction
        self.episode_info = dict(episode_info or {})
        self.step = 0
        self.forward_moves = 0  # MOVE_FORWARD actions answered so far (`stop_after_forward`)
        # the executed actions integrated (`route_distance`); a MeasuredOdometry once the first frame
        # comes with a position
        self.odometry: DeadReckoning | MeasuredOdometry = DeadReckoning()
        # `route_distance`: the odometry (m) at which this episode's calls answer STOP, None when off
        self.route_predicted_m = None if self.route_distance is None else self.route_distance.predict(instruction)
        self.route_budget_m = None if self.route_distance is None else self.route_distance_factor * self.route_predicted_m
        # `goal_room`: the goal's room type the words name (None: none named, or the rule is off), and
        # how many calls in a row the head has put it at or above the rule's threshold
        self.goal_room_class = None if self.goal_room is None else self.goal_room.words.room(instruction)
        self.goal_room_run = 0
        goal_detector = self.goal_detector
        # `goal_detector`: the landmark phrase the words stop at (None: none, or the rule is off) and
        # the detector's P(it in view) at each call
        self.goal_phrase = None if goal_detector is None else goal_detector.detector.goal_phrase(instruction)
        self.goal_detector_room = None if goal_detector is None else goal_detector.detector.goal_room(instruction)
        self.goal_detector_p: list[float] = []
        self.goal_detector_room_p: list[float | None] = []
        self.blocked = False  # `turn_when_blocked`: this call's frame equals the one before its MOVE_FORWARD
        self.blocked_calls = 0  # calls at which `turn_when_blocked` ruled MOVE_FORWARD out
        self._previous_frame: np.ndarray | None = None  # the frame before the last action (`_track_frames`)
        self._pending: list[int] = []  # actions of the last call whose frame has not arrived yet
        self.stats = []
        self.decisions = []
        self.rooms: list[int] = []  # the room class each turn's query named (room hints only)
        self.features: list[dict[int, torch.Tensor]] = []
        self.pixels: list[torch.Tensor] = []  # VLM patches per frame, kept only to re-encode
        self._image_cache: list[torch.Tensor] = []
        self._delta_cache: list[dict[int, torch.Tensor]] = []
        if self.stream is not None:
            self.stream.reset()
            self.retention.reset(segment_embeddings=self.segment_embeddings(instruction).to(self.policy.device))
        self._prefix_cache = None
        self._window: _Window | None = None
        if self.reuse_history and self.processor.config.prompt_mode == "per_step":
            self._prefix_cache = self.policy.prefill_prefix(self.processor.encode_prompt(instruction, 0, self._step_hint()))

    @property
    def between_calls(self) -> bool:
        """Whether frame `step` falls between two calls of a policy answering k > 1 actions per
        call (step % k != 0): `observe` takes such a frame, a dialogue policy's `act` refuses it
        (a per-step policy may act there, its history then holds only the call frames)."""
        return self.step % self.processor.config.actions_per_call != 0

    @torch.no_grad()
    def act(self, rgb, executed: list[int] | None = None, room: int | None = None, position=None) -> list[int]:
        """`rgb: uint8 [H, W, 3]` → the k actions of this step (Habitat ids); see `last_stats`.

        `executed`: the k actions that run at this step instead of the policy's (a DAgger
        teacher's step). The frame is streamed and kept as at any step, nothing is chosen (no
        decision is recorded), and in dialogue mode the turn shows `executed` as its answer, so
        the later turns see what the agent did, as a DAgger window trains them.
        `room`: with room hints (`Processor.room_hints`), the room class this turn's query names
        (told, e.g. by a simulator: an oracle); None reads it from the policy's own logits at the
        name's position, restricted to the rooms' first tokens. `rooms` keeps each step's.
        `position`: where the camera was when `rgb` was taken, [x, y, z] metres in any fixed frame
        (a robot's odometry); given at every frame of an episode (`act` and `observe`), the
        odometry and the blocked test read it instead of the actions and frames (class docstring)."""
        if self.instruction is None:
            raise RuntimeError("Agent.act called before Agent.reset(instruction)")
        k = self.processor.config.actions_per_call
        if executed is not None and len(executed) != k:
            raise ValueError(f"Agent.act: executed must hold this policy's {k} actions per call, got {list(executed)}")
        if self.processor.config.prompt_mode == "dialogue" and self.between_calls:
            raise ValueError(f"Agent.act at frame {self.step}: a dialogue policy answering {k} actions per call takes a "
                             f"turn every {k}th frame; give it the {k - 1} frames between calls with Agent.observe")
        if room is not None:
            self.processor.room_name_ids(room)  # a policy without room hints, or a class out of range: one clear error
        device = self.policy.device
        self.blocked = self._arrive(rgb, position) and self.turn_when_blocked
        self.blocked_calls += self.blocked
        gfm_and_retention, retention_s, kv_bytes = self._stream(rgb)

        start = time.perf_counter()
        if self.processor.config.prompt_mode == "dialogue":
            decision, prompt_tokens, num_history = self._dialogue_turn(executed, room)
        else:
            decision, prompt_tokens, num_history = self._per_step_prompt(executed)
        _sync(device)
        vlm_s = time.perf_counter() - start
        if decision is None:
            # a forced dialogue turn is fed once when the window's cache is kept, else nothing runs
            actions, passes = [int(a) for a in executed], int(prompt_tokens > 0 and self.reuse_history)
        else:
            self.decisions.append(decision)
            actions, passes = list(decision.actions), decision.forward_passes
            if self.stop_threshold is not None and self._stop_allowed() and \
                    stop_probability(self.processor, decision.first_logits) >= self.stop_threshold:
                actions = [STOP]
            if self._route_walked() or self._in_goal_room(decision) or self._sees_goal(rgb):
                actions = [STOP]
        self.forward_moves += sum(a == MOVE_FORWARD for a in actions)
        self._pending = list(actions)
        self._remember_frame(rgb)

        self.stats.append(
            StepStats(
                step=self.step,
                actions=actions,
                latency_gfm_s=gfm_and_retention - retention_s,
                latency_retention_s=retention_s,
                latency_vlm_s=vlm_s,
                kv_bytes=kv_bytes,
                prompt_tokens=prompt_tokens,
                history_frames=num_history,
                vlm_forward_passes=passes,
            )
        )
        self.step += 1
        return actions

    @torch.no_grad()
    def observe(self, rgb, position=None) -> tuple[float, float, int]:
        """`rgb: uint8 [H, W, 3]`, a frame seen between two calls of a policy answering k > 1
        actions per call (after each of a call's first k - 1 actions): streamed through the GFM
        and kept as a possible memory frame, with no VLM turn, as training's feature cache (every
        frame streamed) and memory frames assume. A dialogue policy needs all k - 1 of them.
        `position`: the frame's measured position, as for `act`. Returns (GFM s, retention s,
        KV-memory bytes) of the frame."""
        if self.instruction is None:
            raise RuntimeError("Agent.observe called before Agent.reset(instruction)")
        k = self.processor.config.actions_per_call
        if not self.between_calls:
            raise ValueError(f"Agent.observe at frame {self.step}: with {k} action(s) per call this frame is a "
                             "call's (Agent.act); observe only the frames between calls")
        self._arrive(rgb, position)
        gfm_and_retention, retention_s, kv_bytes = self._stream(rgb)
        self._remember_frame(rgb)
        self.step += 1
        return gfm_and_retention - retention_s, retention_s, kv_bytes

    def _stream(self, rgb):
        """Stream frame `self.step` through the GFM and keep its features and VLM input
        (`_keep_frame`): (GFM + retention s, retention s, KV bytes)."""
        device = self.policy.device
        frame, pixels = self.processor.preprocess(rgb)
        gfm_and_retention = retention_s = 0.0
        kv_bytes = 0
        if self.stream is not None:
            start = time.perf_counter()
            out = self.stream.step(frame.to(device))
            _sync(device)
            gfm_and_retention = time.perf_counter() - start
            retention_s = out.seconds["retention"]
            kv_bytes = int(out.memory_bytes)
            self.features.append({d: out.features[d].detach().to("cpu") for d in self.fusion_depths})
        # Φ₁₁ ran once for retention this step (navigation); the fusion Δ of this frame reuses it
        phi = self._shared_phi.take() if self._shared_phi is not None else None
        projections = {self._shared_phi.site: phi[None]} if phi is not None else None
        self._keep_frame(pixels, projections)
        return gfm_and_retention, retention_s, kv_bytes

    def _arrive(self, rgb, position=None) -> bool:
        """A new frame (and its measured `position`, or None): the outcome of the oldest action not
        yet seen, integrated into `odometry`. Returns whether that action was a MOVE_FORWARD that
        did not move: it left the frame unchanged (frames are compared only when a rule reads them,
        `_track_frames`) or, with positions, moved less than `BLOCKED_FRACTION` of a step. The
        episode's first frame decides whether positions are read; every later one must agree."""
        measured = isinstance(self.odometry, MeasuredOdometry)
        if self.step == 0:
            if position is not None:
                self.odometry = MeasuredOdometry(position)
            return False
        if (position is not None) != measured:
            said = "came with a position" if measured else "came without one"
            raise ValueError(f"frame {self.step}: the episode's first frame {said}; give every frame of an episode "
                             "its measured position, or none")
        action = self._pending.pop(0) if self._pending else None
        if measured:
            return self.odometry.step(action, position)
        if action is None:
            return False
        blocked = (self._track_frames and action == MOVE_FORWARD and self._previous_frame is not None
                   and np.array_equal(rgb, self._previous_frame))
        self.odometry.step(action, moved=not blocked)
        return blocked

    def _remember_frame(self, rgb) -> None:
        """Keep this frame as the one before the next action (only `_arrive` reads it, for
        `turn_when_blocked` and the odometry of `route_distance`)."""
        if self._track_frames:
            self._previous_frame = np.array(rgb, copy=True)

    def _route_walked(self) -> bool:
        """Whether the odometry of the model's kind has reached this episode's `route_budget_m`
        (`route_distance`)."""
        return self.route_budget_m is not None and self._walked_m() >= self.route_budget_m

    def _walked_m(self) -> float:
        """The odometry of the `route_distance` model's kind: path covered, or distance from the start (m)."""
        return self.odometry.path_m if self.route_distance.target == "path_length" else self.odometry.displacement_m

    def _in_goal_room(self, decision) -> bool:
        """Whether the `goal_room` rule fires at this call (class docstring); counts the run of
        calls whose head gives the goal's room type at least the threshold."""
        if self.goal_room_class is None:
            return False
        rule = self.goal_room
        self.goal_room_run = self.goal_room_run + 1 if \
            float(decision.subgoal_probs[self.goal_room_class]) >= rule.threshold else 0
        if self.goal_room_run < rule.calls:
            return False
        return rule.after == 0 or self._walked_m() >= rule.after * self.route_predicted_m

    def _sees_goal(self, rgb) -> bool:
        """Whether the `goal_detector` rule fires at this call (class docstring); records its Ps."""
        if self.goal_phrase is None:
            return False
        phrase_p, room_p = self.goal_detector.score(rgb, self.goal_phrase, self.goal_detector_room)
        self.goal_detector_p.append(phrase_p)
        self.goal_detector_room_p.append(room_p)
        return self.goal_detector.fires(self.goal_detector_p, self.goal_detector_room_p)

    def _stop_allowed(self) -> bool:
        """Whether this call may answer STOP at all (`stop_after_forward`)."""
        return self.forward_moves >= self.stop_after_forward

    def _ruled_out(self) -> tuple[int, ...]:
        """The actions this call's scoring may not choose first: STOP under `stop_threshold` (which
        decides STOP by itself) and before `stop_after_forward` forward moves; MOVE_FORWARD when
        `turn_when_blocked` and the last forward move was blocked."""
        stop = () if self.stop_threshold is None and self._stop_allowed() else (STOP,)
        return stop + ((MOVE_FORWARD,) if self.blocked else ())

    def _step_hint(self) -> int | None:
        """What this step's query says of its frame with step hints (its index), else None."""
        return self.step if self.processor.step_hints else None

    def _per_step_prompt(self, executed: list[int] | None):
        """(decision, prompt tokens, history frames) of the per-step prompt at this step; with
        `executed` nothing runs ((None, 0, 0))."""
        if executed is not None:
            return None, 0, 0
        history = sample_history(self.step, self.processor.config.num_history)
        frames = [*history, self.step]
        prompt = self.processor.encode_prompt(self.instruction, len(history), self._step_hint())
        images, deltas = self._frame_inputs(frames)
        decision = self.policy.decide(prompt, images, deltas, prefix_cache=self._prefix_cache, decoding=self.decoding,
                                      ruled_out=self._ruled_out())
        return decision, len(prompt), len(history)

    def _dialogue_turn(self, executed: list[int] | None, room: int | None):
        """(decision, window tokens, memory frames) of this step's turn in its dialogue window;
        with `executed` the turn is fed with it as the answer and nothing is chosen (decision None).
        With room hints the query names `room`, or the room the policy reads up to the name."""
        c = self.processor.config
        first = self.step == window_start(self.step, c.window_frames)
        if first:
            memory = sample_history(self.step, c.num_history)
            self._window = _Window(self.processor.window_prefix(self.instruction, len(memory)), [*memory], len(memory),
                                   [], None)
        window = self._window
        window.frames.append(self.step)
        before, after = self.processor.turn_query_parts(first, self._step_hint())
        head = window.ids + window.pending + before
        if self.reuse_history:
            if first:
                window.cache = self.policy.new_cache()
                memory = window.frames[:-1]
                self.policy.feed(window.cache, torch.tensor([window.ids]), 0, *self._frame_inputs(memory))
            cache, begin = window.cache, len(window.ids)
            images, deltas = self._frame_inputs([self.step])
        elif executed is None or (self.processor.room_hints and room is None):
            cache, begin = self.policy.new_cache(), 0
            images, deltas = self._frame_inputs(window.frames)
        if self.processor.room_hints:
            if room is None:  # the policy names the room: fed up to the name, read from its first-token logits
                logits, _ = self.policy.feed(cache, torch.tensor([head]), begin, images, deltas)
                room = int(torch.argmax(logits[torch.tensor(self.processor.room_first_tokens, device=logits.device)]))
                begin, images, deltas = len(head), None, {}
            self.rooms.append(int(room))
        ids = head + self.processor.room_name_ids(room) + after  # room is None without hints (act refuses one)
        if executed is not None:  # the cache takes the turn; its answer is fed with the next turn's tokens
            if self.reuse_history:
                self.policy.feed(cache, torch.tensor([ids]), begin, images, deltas)
            window.ids, window.pending = ids, self.processor.shown_answer(list(executed))
            return None, len(ids), window.num_memory
        decision, fed = self.policy.decide_turn(cache, torch.tensor([ids]), begin, images, deltas, self.decoding,
                                                ruled_out=self._ruled_out())
        answer = self.processor.shown_answer(list(decision.actions))
        window.ids = ids + answer[:fed]
        window.pending = answer[fed:]
        return decision, len(ids), window.num_memory

    def _keep_frame(self, pixels: torch.Tensor, projections: dict[str, torch.Tensor] | None) -> None:
        """Keep this step's frame: its ViT embedding and fusion Δ (`reuse_history`; `projections`:
        this frame's Φ outputs already computed for retention), else its pixels."""
        if self.reuse_history:
            self._image_cache.append(self.policy.encode_images(pixels, 1))
            self._delta_cache.append(self.policy.fusion_deltas(self._geometry([self.step]), projections))
        else:
            self.pixels.append(pixels)

    def _frame_inputs(self, frames: list[int]) -> tuple[torch.Tensor | None, dict[int, torch.Tensor]]:
        """Image embeddings `[len(frames) · tokens_per_image, D]` (None for no frames) and fusion Δ
        of `frames` in order: from the per-frame caches, or re-encoded without `reuse_history`."""
        if not frames:
            return None, {}
        if self.reuse_history:
            images = torch.cat([self._image_cache[f] for f in frames])
            return images, {k: torch.cat([self._delta_cache[f][k] for f in frames]) for k in self._delta_cache[frames[0]]}
        images = self.policy.encode_images(torch.cat([self.pixels[f] for f in frames]), len(frames))
        return images, self.policy.fusion_deltas(self._geometry(frames))

    def _geometry(self, frames: list[int]) -> dict[int, torch.Tensor]:
        return {d: torch.stack([self.features[f][d] for f in frames]) for d in self.fusion_depths}


@dataclass
class _Window:
    """The dialogue window in progress: its token ids so far (`pending`: answer tokens of the last
    turn not yet in the cache), the frames it shows (its `num_memory` memory frames, then one per
    turn) and its cache."""

    ids: list[int]
    frames: list[int]
    num_memory: int
    pending: list[int]
    cache: object


def stop_probability(processor, first_logits: torch.Tensor) -> float:
    """Softmax probability of STOP's first token among the actions' distinct first tokens
    (`first_logits [4]` of a `Decision`, by action id; actions sharing a first token count once)."""
    firsts = [pieces[0] for pieces in processor.action_pieces(0)]
    distinct = [a for a, token in enumerate(firsts) if token not in firsts[:a]]
    probs = first_logits[distinct].softmax(0)
    return float(probs[distinct.index(firsts.index(firsts[STOP]))])


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
