"""Geometry pretraining of a small GFM (VGGT architecture) on rendered depth, points and poses.

The model is trained frame-causally (`VGGT(images, causal=True)`, StreamVGGT's batch mode), which
equals streaming it frame by frame, so what it learns is what `GeometryStream` runs. The 24
alternating layers are kept (depths 11/17/23 and 24-layer budgets apply unchanged); only widths
are small. Losses: `adageovln.training.geometry_losses` (VGGT's camera, depth and point losses).

Presets: `small` (the shipped GFM: 112×112 clips of 4 frames, the small policy's GFM input) and
`tiny` (tests).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

from adageovln.config import preset_lookup
from adageovln.geometry import VGGT, VGGTConfig
from adageovln.training.distributed import DistContext
from adageovln.training.geometry_clips import GeometryClips
from adageovln.training.geometry_losses import GeometryLossConfig, depth_metrics, geometry_loss, make_targets
from adageovln.training.loop import LoopConfig, OptimConfig, config_dict, finished_before, save_recipe, train


@dataclass
class GeometryPretrainConfig:
    """What to pretrain on and how.

    - `gfm_preset`: architecture (`VGGTConfig.preset`); `init`: optional GFM folder to start from.
    - `data` / `val_data`: trajectory roots with geometry (`adageovln.data.trajectories`).
    - `image_size`: (H, W) the clips are resized to; `clip_frames` S, `max_stride`.
    - `val_clips`: clips of `val_data` for the depth metrics (AbsRel, δ<1.25).
    """

    gfm_preset: str = "small"
    init: str | None = None
    data: str = ""
    val_data: str | None = None
    image_size: tuple[int, int] = (112, 112)
    clip_frames: int = 4
    max_stride: int = 3
    val_clips: int = 24
    loss: GeometryLossConfig = field(default_factory=GeometryLossConfig)
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=5e-4, warmup_steps=10))
    loop: LoopConfig = field(default_factory=lambda: LoopConfig(max_steps=240, global_batch=2, save_every=20, log_every=10))


GEOMETRY_PRESETS = {
    "small": lambda: GeometryPretrainConfig(),
    "tiny": lambda: GeometryPretrainConfig(
        gfm_preset="tiny", image_size=(28, 28), clip_frames=3, val_clips=2,
        loop=LoopConfig(max_steps=4, global_batch=2, save_every=2, log_every=1),
    ),
}


def geometry_preset(name: str) -> GeometryPretrainConfig:
    return preset_lookup(GEOMETRY_PRESETS, name, "pretrain-geometry preset")()


class GeometryTask:
    """The `training.loop.Task` of geometry pretraining (loss units: clips)."""

    def __init__(self, config: GeometryPretrainConfig, model: VGGT | None = None) -> None:
        self.config = config
        if model is None:
            torch.manual_seed(config.loop.seed)
            model = VGGT.from_pretrained(config.init) if config.init else VGGT(VGGTConfig.preset(config.gfm_preset))
        self.model = model
        model.requires_grad_(True)
        self.clips = GeometryClips(config.data, config.image_size, config.clip_frames, config.max_stride, config.loop.seed)
        self.val = None
        if config.val_data:
            self.val = GeometryClips(config.val_data, config.image_size, config.clip_frames, config.max_stride, config.loop.seed + 1)

    def num_samples(self) -> int:
        return len(self.clips)

    def units(self, indices: list[int], positions: list[int]) -> float:
        return float(len(indices))

    def micro_loss(self, module, indices: list[int], positions: list[int]):
        clip = self.clips.batch(indices, positions)
        outputs = module(clip.images, causal=True)
        targets = make_targets(clip.depth, clip.extrinsics, clip.intrinsics, scale_normalise=self.config.loss.scale_normalise)
        total = clip.images.new_zeros(())
        sums: dict[str, float] = {}
        for b in range(clip.images.shape[0]):
            one = {k: (v[b : b + 1] if isinstance(v, torch.Tensor) else [x[b : b + 1] for x in v]) for k, v in outputs.items()}
            t = type(targets)(*(getattr(targets, f.name)[b : b + 1] for f in dataclasses.fields(targets)))
            terms = geometry_loss(one, t, self.config.loss)
            total = total + terms["loss"]
            for k, v in terms.items():
                if k != "loss":
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
        return total, sums

    def save_pretrained(self, folder: Path, state_dict: dict | None = None) -> None:
        if state_dict is not None:
            raise NotImplementedError("geometry pretraining runs with DDP only (--sharding none); small GFMs need no sharding")
        self.model.save_pretrained(folder)

    def load_pretrained(self, folder: Path) -> None:
        from safetensors.torch import load_file

        state = load_file(str(Path(folder) / "model.safetensors"))
        self.model.load_state_dict(state, strict=True)

    @torch.no_grad()
    def validate(self, step: int) -> dict[str, float] | None:
        if self.val is None:
            return None
        return evaluate_depth(self.model, self.val, self.config.val_clips)


@torch.no_grad()
def evaluate_depth(model: VGGT, clips: GeometryClips, num_clips: int) -> dict[str, float]:
    """AbsRel and δ<1.25 (per-frame median scaling) of causal depth predictions on `num_clips`
    clips spread evenly over `clips`, plus the validation loss terms."""
    was_training = model.training
    model.eval()
    n = len(clips)
    chosen = sorted({int(i * n / num_clips) for i in range(num_clips)})
    totals = {"abs_rel_sum": 0.0, "delta1_sum": 0.0, "pixels": 0}
    for i in chosen:
        clip = clips.batch([i], [i])
        out = model(clip.images, causal=True, heads=("depth",))
        valid = torch.isfinite(clip.depth) & (clip.depth > 0)
        m = depth_metrics(out["depth"][0, ..., 0], clip.depth[0], valid[0])
        for k in totals:
            totals[k] += m[k]
    model.train(was_training)
    px = max(1, totals["pixels"])
    return {"abs_rel": totals["abs_rel_sum"] / px, "delta1": totals["delta1_sum"] / px, "clips": float(len(chosen))}


def pretrain_geometry(config: GeometryPretrainConfig, out: str | Path, resume: bool = False,
                      ctx: DistContext | None = None, stop_after: int | None = None, end_at: int | None = None,
                      log=print):
    """Pretrain (or resume) into `out`; the final GFM is written to `{out}/final` (save_pretrained).

    `end_at`: end at this step (its checkpoint's `model/` is the result; no `final/`), see `loop.train`.
    Returns (task, result); (None, result) for a resume of a run that had finished before, which
    loads nothing (`loop.finished_before`)."""
    out = Path(out)
    ctx = ctx or DistContext()
    run_config = {"command": "pretrain-geometry", **config_dict(config)}
    done = finished_before(out, run_config, config.loop.max_steps, ctx, log) if resume else None
    if done is not None:
        return None, done
    task = GeometryTask(config)
    save_recipe(config, out, ctx)
    init_file = out / "init_validation.json"
    if ctx.is_main and task.val is not None and not resume and not init_file.exists():
        out.mkdir(parents=True, exist_ok=True)
        init_file.write_text(json.dumps(evaluate_depth(task.model, task.val, config.val_clips), indent=2) + "\n")
    result = train(task, config.optim, config.loop, out, run_config, ctx=ctx, resume=resume,
                   stop_after=stop_after, end_at=end_at, log=log)
    if ctx.is_main and result.writes_final:
        task.model.save_pretrained(out / "final")
        summary = result.summary()
        if task.val is not None:
            summary["validation"] = evaluate_depth(task.model, task.val, config.val_clips)
        (out / "final" / "training_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return task, result
