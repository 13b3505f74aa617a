"""Semantic pretraining of a policy's own vision tower on the built-in world's frames.

The small presets' VLM vision tower starts from scratch and, trained by the action loss alone,
learns little of what instructions name: a token-mean probe of the shipped policy's image tokens
tells the nearest landmark in view (25 classes, 23 of them in the held-out frames) at a held-out
balanced accuracy of 0.20 (session 33, `probe-actions --target objects --readout token_mean`);
trained here on 1,194 generated houses (`world views`) it tells them at 0.43. This stage teaches it before SFT, the
way a pretrained VLM's vision tower arrives knowing objects: every frame of world trajectories is
labelled from its house and pose (`training.action_probe.frame_targets`: the category and the
colour of the nearest landmark in view within `view_m` m, the room type), and the vision tower
and merger (`AdaGeoVLNPolicy.encode_images`) are trained with one token-mean readout per target
(`action_probe.TokenMeanReadout` over the frame's merged tokens) and class-balanced
cross-entropy. The rest of the policy (decoder, fusion, GFM) is frozen and unchanged, so the
result is a policy checkpoint to start SFT from (`train --init`); the readouts are saved beside
it (`vision_heads.safetensors`) for resuming and scoring, and the policy does not read them.

Loss units are frames; the validation (every `loop.val_every` steps and at the end) is each
target's balanced accuracy of the trained readouts on frames spread evenly over `val_data`
(held-out houses).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from adageovln.data.trajectories import Trajectories
from adageovln.errors import ConfigError
from adageovln.training.action_probe import TARGET_CLASSES, TokenMeanReadout, frame_targets
from adageovln.training.distributed import DistContext
from adageovln.training.loop import LoopConfig, OptimConfig, config_dict, finished_before, save_recipe, train
from adageovln.training.sft import action_weights, per_action_recall

VISION_TARGETS = ("objects", "colors", "rooms", "doors")  # the per-frame targets this stage may train on
DEFAULT_VISION_TARGETS = ("objects", "colors", "rooms")
HEADS_FILE = "vision_heads.safetensors"


@dataclass
class VisionPretrainConfig:
    """- `init`: the policy checkpoint whose vision tower is trained (e.g. checkpoints/small).
    - `data` / `val_data`: built-in world trajectory roots (`scene_id` and per-frame `poses`);
      `world`: the world build whose houses label `data` (`world views`' folder for its views),
      `val_world` the one that labels `val_data` (default: `world`).
    - `targets`: a subset of `VISION_TARGETS`; `view_m` / `hfov_deg`: the landmark view
      (`action_probe.frame_targets`); `hidden`: the readouts' MLP width.
    - `class_balance`: exponent p of the per-class loss weight (1 / freq)^p (`sft.action_weights`).
    - `val_frames`: validation frames, spread evenly over `val_data`.
    """

    init: str = ""
    data: list[str] = field(default_factory=list)
    val_data: str | None = None
    world: str = ""
    val_world: str | None = None
    targets: tuple[str, ...] = DEFAULT_VISION_TARGETS
    view_m: float = 3.0
    hfov_deg: float = 90.0
    hidden: int = 128
    class_balance: float = 0.5
    val_frames: int = 2048
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=1e-3, warmup_steps=20))
    loop: LoopConfig = field(default_factory=lambda: LoopConfig(max_steps=600, global_batch=64, save_every=100,
                                                                log_every=20, val_every=100))

    def __post_init__(self) -> None:
        unknown = [t for t in self.targets if t not in VISION_TARGETS]
        if unknown or not self.targets:
            raise ConfigError(f"vision pretraining targets must be a non-empty subset of {VISION_TARGETS}, got "
                              f"{list(self.targets)}")


class WorldFrames:
    """Every frame of the world trajectory roots `roots` with its class per target: `index[i]` =
    (root, trajectory, frame), `targets [N, len(targets)]` (-1: none)."""

    def __init__(self, roots: list[str], world: str, targets: tuple[str, ...], view_m: float, hfov_deg: float) -> None:
        self.roots = [Trajectories(r) for r in roots]
        labellers = [frame_targets(t, world, view_m, hfov_deg) for t in targets]
        self.index: list[tuple[int, int, int]] = []
        rows: list[list[int]] = []
        for r, root in enumerate(self.roots):
            for j, entry in enumerate(root.entries):
                per_target = [label(entry) for label in labellers]
                for k in range(entry.num_frames):
                    self.index.append((r, j, k))
                    rows.append([t[k] for t in per_target])
        self.targets = torch.tensor(rows, dtype=torch.long).reshape(len(rows), len(targets))

    def __len__(self) -> int:
        return len(self.index)

    def pixels(self, policy, indices: list[int]) -> torch.Tensor:
        """The policy processor's pixel rows of frames `indices`, image after image."""
        rows = []
        for i in indices:
            r, j, k = self.index[i]
            rgb = self.roots[r].rgb(j, [k])[0]
            rows.append(policy.processor.preprocess(np.ascontiguousarray(rgb))[1])
        return torch.cat(rows)


class VisionReadouts(nn.Module):
    """The policy (only its vision tower trains) and one token-mean readout per target:
    `forward(pixels, num_images)` → `{target: logits [num_images, classes]}`."""

    def __init__(self, policy, targets: tuple[str, ...], hidden: int) -> None:
        super().__init__()
        self.policy = policy
        policy.requires_grad_(False)
        policy.vlm.model.visual.requires_grad_(True)
        tokens, width = policy.processor.config.tokens_per_image, int(policy.vlm.config.text_config.hidden_size)
        self.heads = nn.ModuleDict({t: TokenMeanReadout(tokens, width, hidden, True, len(TARGET_CLASSES[t]))
                                    for t in targets})

    def forward(self, pixels: torch.Tensor, num_images: int) -> dict[str, torch.Tensor]:
        tokens = self.policy.encode_images(pixels, num_images).float()
        tokens = tokens.reshape(num_images, -1, tokens.shape[-1])
        return {t: head(tokens) for t, head in self.heads.items()}


class VisionTask:
    """The `training.loop.Task` of vision pretraining (loss units: frames)."""

    def __init__(self, config: VisionPretrainConfig, policy=None) -> None:
        from adageovln.policy import AdaGeoVLNPolicy

        if not config.init:
            raise ConfigError("vision pretraining starts from a policy checkpoint: pass --init (e.g. checkpoints/small)")
        if not config.data:
            raise ConfigError("vision pretraining needs built-in world trajectory roots: pass --data ROOT [ROOT ...]")
        self.config = config
        torch.manual_seed(config.loop.seed)
        policy = policy if policy is not None else AdaGeoVLNPolicy.from_pretrained(config.init)
        self.model = VisionReadouts(policy, tuple(config.targets), config.hidden)
        self.policy = policy
        self.frames = WorldFrames(list(config.data), config.world, tuple(config.targets), config.view_m,
                                  config.hfov_deg)
        self.weights = [action_weights([y for y in column.tolist() if y >= 0], config.class_balance,
                                       len(TARGET_CLASSES[t])) for t, column in zip(config.targets, self.frames.targets.T)]
        self.val = None
        if config.val_data:
            self.val = WorldFrames([config.val_data], config.val_world or config.world, tuple(config.targets),
                                   config.view_m, config.hfov_deg)

    def num_samples(self) -> int:
        return len(self.frames)

    def units(self, indices: list[int], positions: list[int]) -> float:
        return float(len(indices))

    def micro_loss(self, module, indices: list[int], positions: list[int]):
        pixels = self.frames.pixels(self.policy, indices)
        logits = module(pixels, len(indices))
        targets = self.frames.targets[indices].to(pixels.device)
        total = pixels.new_zeros((), dtype=torch.float32)
        metrics: dict[str, float] = {}
        for c, (name, weight) in enumerate(zip(self.config.targets, self.weights, strict=True)):
            target = targets[:, c]
            loss = F.cross_entropy(logits[name], target, weight=weight.to(pixels.device), ignore_index=-1,
                                   reduction="sum")
            total = total + loss
            metrics[f"{name}_ce"] = float(loss.detach())
            metrics[f"{name}_acc"] = float((logits[name].argmax(1) == target).sum())
        return total, metrics

    def save_pretrained(self, folder: Path, state_dict: dict | None = None) -> None:
        from safetensors.torch import save_model

        if state_dict is not None:
            raise NotImplementedError("vision pretraining runs with DDP only (--sharding none): the small vision "
                                      "towers need no sharding")
        folder = Path(folder)
        self.policy.save_pretrained(folder)
        save_model(self.model.heads, str(folder / HEADS_FILE))

    def load_pretrained(self, folder: Path) -> None:
        from safetensors.torch import load_model

        from adageovln.policy.modeling import MODEL_FILE

        load_model(self.policy, str(Path(folder) / MODEL_FILE), strict=True)
        load_model(self.model.heads, str(Path(folder) / HEADS_FILE), strict=True)

    @torch.no_grad()
    def validate(self, step: int) -> dict[str, float] | None:
        return None if self.val is None else evaluate_readouts(self.model, self.val, self.config)


@torch.no_grad()
def evaluate_readouts(model: VisionReadouts, frames: WorldFrames, config: VisionPretrainConfig,
                      batch: int = 64) -> dict[str, float]:
    """Each target's `val_{target}_balanced` accuracy (and its majority baseline) on up to
    `config.val_frames` frames of `frames`, spread evenly."""
    was_training = model.training
    model.eval()
    n = len(frames)
    chosen = sorted({int(i * n / config.val_frames) for i in range(min(n, config.val_frames))})
    predicted: dict[str, list[torch.Tensor]] = {t: [] for t in config.targets}
    for start in range(0, len(chosen), batch):
        part = chosen[start : start + batch]
        logits = model(frames.pixels(model.policy, part), len(part))
        for t in config.targets:
            predicted[t].append(logits[t].argmax(1).cpu())
    model.train(was_training)
    out: dict[str, float] = {"val_frames": float(len(chosen))}
    for c, t in enumerate(config.targets):
        target = frames.targets[chosen, c]
        keep = target >= 0
        names = TARGET_CLASSES[t]
        out[f"val_{t}_balanced"] = per_action_recall(torch.cat(predicted[t])[keep], target[keep], names)["balanced_accuracy"]
        out[f"val_{t}_majority"] = 1.0 / len(target[keep].unique())
    return out


def pretrain_vision(config: VisionPretrainConfig, out: str | Path, resume: bool = False,
                    ctx: DistContext | None = None, stop_after: int | None = None, end_at: int | None = None,
                    log=print):
    """Pretrain (or resume) into `out`; the policy with its trained vision tower goes to
    `{out}/final` (save_pretrained, the readouts beside it), with `training_summary.json` holding
    the final validation. (Before training the readouts are untrained: the fair "before" is a probe
    of the init's frozen tokens, `probe-actions --policy INIT --readout token_mean`, and the same
    probe of the result is the fair "after".) Returns (task, result); (None, result) for a resume of a run
    that had finished before (`loop.finished_before`). `end_at`: see `loop.train`."""
    out = Path(out)
    ctx = ctx or DistContext()
    run_config = {"command": "pretrain-vision", **config_dict(config)}
    done = finished_before(out, run_config, config.loop.max_steps, ctx, log) if resume else None
    if done is not None:
        return None, done
    task = VisionTask(config)
    save_recipe(config, out, ctx)
    parameters = [p for p in task.model.parameters() if p.requires_grad]
    result = train(task, config.optim, config.loop, out, run_config, ctx=ctx, resume=resume, parameters=parameters,
                   stop_after=stop_after, end_at=end_at, log=log)
    if ctx.is_main and result.writes_final:
        task.save_pretrained(out / "final")
        summary = {**result.summary(), "config": dataclasses.asdict(config)}
        if task.val is not None:
            summary["validation"] = evaluate_readouts(task.model, task.val, config)
        (out / "final" / "training_summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return task, result
