"""The optimisation loop shared by geometry pretraining and policy SFT.

One optimizer step consumes one global batch of `global_batch` sample positions. Positions are
global sample counters: position p reads sample `order(epoch)[p mod N]` with epoch = p // N and
`order` a permutation seeded by (seed, epoch), so the data position of a run is just its step,
and a resumed run reads exactly what the killed one would have read. Rank r of W takes the r-th
contiguous slice of the global batch, split into `grad_accum` micro-batches.

Losses are sums over *units* (answer tokens for SFT, samples for geometry); the loop divides by
the global number of units of the step (all-reduced before the backward), times W because DDP
averages gradients. The update therefore equals the single-process update of the same global
batch, whatever W and `grad_accum` are.

A `Task` supplies the model, the per-micro-batch loss, save/load in the save_pretrained layout
and an optional validation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import nn

from adageovln.compute import DTYPE_CHOICES, compute_dtype
from adageovln.training.checkpoint import CheckpointError, CheckpointManager, rng_state, set_rng_state
from adageovln.training.distributed import (
    DistContext,
    clip_grad_norm,
    full_state_dict,
    load_optimizer_state,
    optimizer_state,
    sync_replicated_grads,
)


@dataclass
class OptimConfig:
    """AdamW with a linear warm-up and a cosine decay to `min_lr_ratio · lr`; gradient clipping."""

    lr: float = 3e-4
    weight_decay: float = 0.05
    beta1: float = 0.9
    beta2: float = 0.95
    warmup_steps: int = 20
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0


@dataclass
class LoopConfig:
    """Step counts and batching.

    - `max_steps`: optimizer steps of the run; `global_batch`: samples per step (all ranks);
      `grad_accum`: micro-batches per rank and step (global_batch must divide by W · grad_accum).
    - `log_every` / `save_every` / `val_every`: in steps (0 disables saving / validation).
    - `keep`: complete checkpoints kept. `dtype`: "fp32" (no autocast), "bf16" (autocast the forward
      in bfloat16) or "auto" (bf16 where the device computes it natively, `adageovln.compute`).
    - `seed`: data order and model init.
    """

    max_steps: int = 100
    global_batch: int = 8
    grad_accum: int = 1
    seed: int = 0
    log_every: int = 10
    save_every: int = 50
    val_every: int = 0
    keep: int = 2
    dtype: str = "fp32"

    def __post_init__(self) -> None:
        if self.dtype not in DTYPE_CHOICES:
            raise ValueError(f"LoopConfig.dtype must be one of {DTYPE_CHOICES}, got {self.dtype!r}")


class Task(Protocol):
    model: nn.Module

    def num_samples(self) -> int: ...

    def units(self, indices: list[int], positions: list[int]) -> float:
        """Loss units of these samples, known before the forward (tokens, samples)."""

    def micro_loss(self, module: nn.Module, indices: list[int], positions: list[int]) -> tuple[torch.Tensor, dict[str, float]]:
        """(sum of the loss over the units of these samples, metric sums) through `module`; a metric
    `x` with a companion `x#count` is averaged over that count, others over the loss units."""

    def save_pretrained(self, folder: Path, state_dict: dict | None = None) -> None:
        """The model's save_pretrained layout; `state_dict` (gathered from FSDP shards) replaces its weights."""

    def load_pretrained(self, folder: Path) -> None: ...

    def validate(self, step: int) -> dict[str, float] | None: ...


def save_recipe(config, out: Path, ctx) -> None:
    """A fresh run's recipe as `{out}/recipe.json` (reusable with `--config`), by the main process;
    nothing once the run folder holds a run (`run_config.json`)."""
    if ctx.is_main and not (out / "run_config.json").exists():
        from adageovln.config import save_config

        out.mkdir(parents=True, exist_ok=True)
        save_config(config, out / "recipe.json")


def cosine_schedule(optimizer: torch.optim.Optimizer, warmup: int, total: int, min_ratio: float):
    def factor(step: int) -> float:
        if warmup and step < warmup:
            return (step + 1) / warmup
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def build_optimizer(parameters: list[nn.Parameter], config: OptimConfig) -> torch.optim.Optimizer:
    """AdamW; no weight decay on vectors (norms, biases, scales, tokens with one axis)."""
    decay = [p for p in parameters if p.dim() >= 2]
    flat = [p for p in parameters if p.dim() < 2]
    groups = [{"params": decay, "weight_decay": config.weight_decay}, {"params": flat, "weight_decay": 0.0}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=config.lr, betas=(config.beta1, config.beta2))


def sample_order(num_samples: int, seed: int, epoch: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return torch.randperm(num_samples, generator=generator)


class _Order:
    """Maps global sample positions to dataset indices (one seeded permutation per epoch)."""

    def __init__(self, num_samples: int, seed: int) -> None:
        if num_samples <= 0:
            raise ValueError("the training set is empty")
        self.n, self.seed = num_samples, seed
        self._cache: dict[int, torch.Tensor] = {}

    def __call__(self, position: int) -> int:
        epoch = position // self.n
        if epoch not in self._cache:
            self._cache = {epoch: sample_order(self.n, self.seed, epoch)}
        return int(self._cache[epoch][position % self.n])


def rank_positions(step: int, loop: LoopConfig, ctx: DistContext) -> list[list[int]]:
    """This rank's micro-batches of global sample positions at `step`."""
    b, w, a = loop.global_batch, ctx.world_size, loop.grad_accum
    if b % (w * a):
        raise ValueError(f"global_batch {b} must be divisible by world_size {w} × grad_accum {a}")
    per_rank = b // w
    start = step * b + ctx.rank * per_rank
    micro = per_rank // a
    return [list(range(start + i * micro, start + (i + 1) * micro)) for i in range(a)]


@dataclass
class RunResult:
    steps: int
    seconds: float
    last_metrics: dict[str, float]
    resumed_from: int | None
    # the run reached max_steps and `{run_dir}/final` is to be written: False also for a resume of a
    # run that had finished and written it before (`finished_before`)
    writes_final: bool = False

    def summary(self) -> dict:
        """The run's `training_summary.json` fields: steps, this session's seconds, last metrics, resumed step."""
        return {"steps": self.steps, "seconds_this_session": round(self.seconds, 1), "last": self.last_metrics,
                "resumed_from": self.resumed_from}


def finished_before(run_dir: str | Path, run_config: dict, max_steps: int, ctx: DistContext | None = None,
                    log: Callable[[str], None] = print) -> RunResult | None:
    """The result of a resume of a run that had reached `max_steps` and written `{run_dir}/final`
    before, read from its files alone (no model, data or cache loaded; nothing written), or None.

    Its `final/` is left as it was: rewriting it would replace that session's summary with an empty
    one and change the folder's digest, on which evaluations of the checkpoint resume. A run folder
    of another config is not finished: the resume goes on, and its config check raises."""
    run_dir = Path(run_dir)
    manager = CheckpointManager(run_dir, run_config)
    summary_path = run_dir / "final" / "training_summary.json"
    if not (summary_path.is_file() and manager.same_config() and manager.latest_step() == max_steps):
        return None
    try:
        last = json.loads(summary_path.read_text()).get("last", {})
    except ValueError:
        last = {}
    if (ctx or DistContext()).is_main:
        log(f"{run_dir} had finished before ({max_steps} steps); {run_dir / 'final'} is left as it was")
    return RunResult(max_steps, 0.0, last, max_steps, writes_final=False)


def train(
    task: Task,
    optim: OptimConfig,
    loop: LoopConfig,
    run_dir: str | Path,
    run_config: dict,
    ctx: DistContext | None = None,
    resume: bool = False,
    parameters: list[nn.Parameter] | None = None,
    stop_after: int | None = None,
    end_at: int | None = None,
    log: Callable[[str], None] = print,
) -> RunResult:
    """Run (or resume) `task` to `loop.max_steps` steps, checkpointing into `run_dir`.

    `parameters`: what the optimizer trains (default: the model's parameters that require grad).
    `stop_after`: stop (without saving) after this many steps, as if killed (tests).
    `end_at`: end the run after this step with a checkpoint there, while the learning-rate schedule
    stays that of `loop.max_steps` (a truncated cosine); `--resume` with a later `end_at` goes on.
    """
    if end_at is not None and not 1 <= end_at <= loop.max_steps:
        raise ValueError(f"end_at must be in 1..max_steps ({loop.max_steps}), got {end_at}; "
                         "raise --max-steps or lower --end-at")
    last_step = loop.max_steps if end_at is None else end_at
    ctx = ctx or DistContext()
    run_dir = Path(run_dir)
    done = finished_before(run_dir, run_config, loop.max_steps, ctx, log) if resume else None
    if done is not None:
        return done
    manager = CheckpointManager(run_dir, run_config, keep=loop.keep)
    if ctx.is_main:
        manager.start(resume)
    ctx.barrier()
    model = task.model
    fsdp = ctx.enabled and ctx.sharding == "fsdp"
    # the full weights go in before FSDP shards them (every rank reads the checkpoint)
    restored = manager.load(task.load_pretrained) if resume and manager.latest() is not None else None
    wrapped = ctx.wrap(model) if fsdp else None  # FSDP replaces the parameters: shard before the optimizer
    if fsdp or parameters is None:
        parameters = [p for p in model.parameters() if p.requires_grad]
    params = parameters
    optimizer = build_optimizer(params, optim)
    scheduler = cosine_schedule(optimizer, optim.warmup_steps, loop.max_steps, optim.min_lr_ratio)
    resumed_from = _restore(restored, model, optimizer, scheduler, ctx, log)
    if wrapped is None:
        wrapped = ctx.wrap(model)
    order = _Order(task.num_samples(), loop.seed)
    logger = _StepLog(run_dir / "log.jsonl", loop, ctx, log)
    last: dict[str, float] = {}
    model.train()
    step = resumed_from or 0
    bf16 = compute_dtype(ctx.device, loop.dtype) == torch.bfloat16
    autocast = (lambda: torch.autocast(ctx.device.type, dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext
    while step < last_step:
        if stop_after is not None and step >= stop_after:
            break
        last = _step(task, wrapped, params, optimizer, scheduler, rank_positions(step, loop, ctx), order, optim, ctx,
                     autocast, fsdp)
        step += 1
        logger.step(step, last, last_step)
        if loop.val_every and step % loop.val_every == 0 and ctx.is_main:
            logger.validation(step, task)
        if loop.save_every and (step % loop.save_every == 0 or step == last_step):
            _save(manager, task, optimizer, scheduler, step, step * loop.global_batch, ctx)
    return RunResult(step, time.perf_counter() - logger.started, last, resumed_from,
                     writes_final=step >= loop.max_steps)


def _restore(restored, model: nn.Module, optimizer, scheduler, ctx: DistContext, log: Callable[[str], None]) -> int | None:
    """Load the optimizer, schedule and RNG state of checkpoint `restored` (its weights are in
    already); its step, or None without a checkpoint."""
    if restored is None:
        return None
    if "optimizer" not in restored.extra:
        raise CheckpointError(f"{restored.folder}: no optimizer state (an FSDP checkpoint from before FSDP "
                              f"resume existed); start a new run with --init {restored.folder / 'model'}")
    load_optimizer_state(model, optimizer, restored.extra["optimizer"], ctx)
    scheduler.load_state_dict(restored.extra["scheduler"])
    rngs = restored.extra["rng"]
    set_rng_state(rngs[min(ctx.rank, len(rngs) - 1)] if isinstance(rngs, list) else rngs)
    log(f"resumed from {restored.folder} (step {restored.step})")
    return restored.step


def _step(task: Task, wrapped: nn.Module, params: list[nn.Parameter], optimizer, scheduler, micro: list[list[int]],
          order: _Order, optim: OptimConfig, ctx: DistContext, autocast, fsdp: bool) -> dict[str, float]:
    """One optimizer step over this rank's micro-batches of sample positions `micro` (gradients
    accumulated, the loss normalised by the global loss units); its metrics, reduced over ranks."""
    indices = [[order(p) for p in m] for m in micro]
    local_units = sum(task.units(ix, pos) for ix, pos in zip(indices, micro))
    total_units = float(ctx.all_reduce_sum(torch.tensor([local_units], dtype=torch.float64))[0])
    sums: dict[str, float] = {}
    loss_sum = 0.0
    for i, (ix, pos) in enumerate(zip(indices, micro)):
        sync = contextlib.nullcontext() if i == len(micro) - 1 else ctx.no_sync(wrapped)
        with sync:
            with autocast():
                loss, metrics = task.micro_loss(wrapped, ix, pos)
            (loss * (ctx.world_size / total_units)).backward()
        loss_sum += float(loss.detach())
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + float(v)
    if fsdp:
        sync_replicated_grads(params, ctx)
    grad_norm = clip_grad_norm(params, optim.grad_clip, ctx) if optim.grad_clip else None
    optimizer.step()
    scheduler.step()
    optimizer.zero_grad(set_to_none=True)
    keys = sorted(sums)
    reduced = ctx.all_reduce_sum(torch.tensor([loss_sum, *[sums[k] for k in keys]], dtype=torch.float64))
    metrics = {"loss": float(reduced[0]) / total_units}
    metrics.update(_normalise(dict(zip(keys, (float(v) for v in reduced[1:]))), total_units))
    if grad_norm is not None:
        metrics["grad_norm"] = float(grad_norm)
    metrics["lr"] = scheduler.get_last_lr()[0]
    return metrics


class _StepLog:
    """The run's log: one `log.jsonl` line per step and per validation (main rank), and a console
    line of the window's mean metrics every `log_every` steps and at the last one."""

    def __init__(self, path: Path, loop: LoopConfig, ctx: DistContext, log: Callable[[str], None]) -> None:
        self.path, self.loop, self.ctx, self.log = path, loop, ctx, log
        self.started = time.perf_counter()
        self.window: dict[str, float] = {}

    def step(self, step: int, metrics: dict[str, float], last_step: int) -> None:
        for k, v in metrics.items():
            self.window[k] = self.window.get(k, 0.0) + v
        self.window["_n"] = self.window.get("_n", 0.0) + 1
        if self.ctx.is_main:
            with open(self.path, "a") as f:
                f.write(json.dumps({"step": step, "time_s": round(time.perf_counter() - self.started, 3), **metrics}) + "\n")
        if step % max(1, self.loop.log_every) == 0 or step == last_step:
            n = self.window.pop("_n")
            shown = " ".join(f"{k} {v / n:.4g}" for k, v in sorted(self.window.items()))
            self.log(f"step {step}/{self.loop.max_steps} {shown} ({time.perf_counter() - self.started:.0f} s)")
            self.window = {}

    def validation(self, step: int, task: Task) -> None:
        """`task.validate(step)` with the model in eval mode and the RNG state left as it was."""
        with torch.random.fork_rng(devices=[]):
            task.model.eval()
            result = task.validate(step)
            task.model.train()
        if result:
            self.log(f"validation at step {step}: " + " ".join(f"{k} {v:.4g}" for k, v in result.items()))
            with open(self.path, "a") as f:
                f.write(json.dumps({"step": step, "validation": result}) + "\n")


def _normalise(sums: dict[str, float], units: float) -> dict[str, float]:
    """Metric sums → means: `x` over `x#count` where the task gave one, else over the loss units."""
    out = {}
    for key, value in sums.items():
        if key.endswith("#count"):
            continue
        count = sums.get(key + "#count")
        if count is None:
            out[key] = value / units
        elif count > 0:
            out[key] = value / count
    return out


def _save(manager: CheckpointManager, task: Task, optimizer, scheduler, step: int, position: int, ctx: DistContext) -> None:
    rngs = [None] * ctx.world_size
    mine = rng_state()
    if ctx.enabled:
        torch.distributed.all_gather_object(rngs, mine)
    else:
        rngs = [mine]
    # under FSDP both gathers are collectives: every rank takes part, rank 0 writes
    optimizer_full = optimizer_state(task.model, optimizer, ctx)
    full = full_state_dict(task.model, ctx) if ctx.sharding == "fsdp" and ctx.enabled else None
    if ctx.is_main:
        state = {"optimizer": optimizer_full, "scheduler": scheduler.state_dict(),
                 "rng": rngs if ctx.enabled else mine, "position": position}
        save_model = task.save_pretrained if full is None else (lambda folder: task.save_pretrained(folder, state_dict=full))
        manager.save(step, save_model, state)
    ctx.barrier()


def config_dict(*configs: Any) -> dict:
    """Merge dataclass configs into one JSON-able dictionary keyed by class name."""
    return {type(c).__name__: dataclasses.asdict(c) for c in configs}
