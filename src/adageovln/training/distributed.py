"""Multi-process training through torch.distributed (launched by torchrun, or one process).

- Data parallel: `DistContext.wrap` puts the model in DistributedDataParallel (gloo on CPU, nccl
  on CUDA). Each optimizer step consumes one *global* batch; rank r takes its contiguous slice, and
  the loop scales each rank's loss so that the averaged gradient equals the single-process
  gradient of the same global batch (see `training.loop`).
- Sharded (the `full` preset on GPUs): `shard_fsdp` applies FSDP2 (`torch.distributed.fsdp.fully_shard`)
  to every decoder layer and vision block, with bf16 parameters / fp32 gradient reduction; the
  embeddings, merger and fusion stay replicated with averaged gradients; checkpoints gather the
  full weights and optimizer state on rank 0 (`torch.distributed.checkpoint.state_dict`), and
  `--resume` loads them on every rank before sharding, so a killed FSDP run resumes exactly. The paper's setting is 8 GPUs on R2R + RxR:
  `torchrun --nproc_per_node 8 -m adageovln.cli train --preset full --sharding fsdp ...`.
"""

from __future__ import annotations

import contextlib
import gc
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    sharding: str = "none"  # "none" (DDP when world_size > 1) or "fsdp"

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def all_reduce_sum(self, values: torch.Tensor) -> torch.Tensor:
        """Sum of `values` (float64 tensor) over ranks (returned; the input is not modified)."""
        out = values.detach().clone()
        if self.enabled:
            dist.all_reduce(out, op=dist.ReduceOp.SUM)
        return out

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def wrap(self, model: nn.Module) -> nn.Module:
        """The module the loop calls: DDP (data parallel), FSDP2 (sharded) or the model itself."""
        if not self.enabled:
            return model
        if self.sharding == "fsdp":
            return shard_fsdp(model, self)
        from torch.nn.parallel import DistributedDataParallel

        ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=ids)

    def no_sync(self, wrapped: nn.Module):
        """Skip the gradient all-reduce of accumulation micro-batches (DDP); a no-op otherwise."""
        if self.enabled and hasattr(wrapped, "no_sync") and self.sharding != "fsdp":
            return wrapped.no_sync()
        return contextlib.nullcontext()


def init_distributed(sharding: str = "none") -> DistContext:
    """From torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK), else a single process."""
    if sharding not in ("none", "fsdp"):
        raise ValueError(f"sharding must be 'none' or 'fsdp', got {sharding!r}")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        device = torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
        return DistContext(device=device, sharding=sharding)
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
        device, backend = torch.device("cuda", local), "nccl"
    else:
        device, backend = torch.device("cpu"), "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return DistContext(rank, world, local, device, sharding)


def shutdown(ctx: DistContext) -> None:
    """Destroy the process group, then free what still refers to it while the interpreter is
    alive: left to interpreter teardown, a gloo process group held by a sharded model sometimes
    aborted the process after a finished run ("terminate called without an active exception",
    SIGABRT; 4 of 36 two-process FSDP runs of the tiny preset, 0 of 40 with the collection)."""
    if ctx.enabled and dist.is_initialized():
        dist.destroy_process_group()
        gc.collect()


def _shard_units(model: nn.Module) -> list[nn.Module]:
    """Transformer blocks to shard one by one: the VLM's decoder layers and vision blocks."""
    vlm = model.vlm
    return [*vlm.model.language_model.layers, *getattr(vlm.model.visual, "blocks", [])]


def shard_fsdp(model: nn.Module, ctx: DistContext) -> nn.Module:
    """FSDP2 over the policy's transformer blocks (each decoder layer / vision block one unit: the
    bulk of the weights); the rest stays replicated with gradients averaged by
    `sync_replicated_grads`: the (tied) embeddings, which the policy calls outside the VLM's
    forward, the vision patch embedding / merger, the final norm and the fusion (whose scalar
    scales FSDP cannot shard). bf16 compute parameters with fp32
    gradient reduction on CUDA; fp32 on CPU (gloo). Returns the policy (called as usual)."""
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    if getattr(model, "vlm", None) is None:
        raise ValueError("--sharding fsdp applies to the policy (a model with a .vlm); use DDP for the GFM")
    mp = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32) if ctx.device.type == "cuda" else MixedPrecisionPolicy()
    for unit in _shard_units(model):
        fully_shard(unit, mp_policy=mp)
    return model


def _is_sharded(tensor: torch.Tensor) -> bool:
    from torch.distributed.tensor import DTensor

    return isinstance(tensor, DTensor)


def sync_replicated_grads(params: list[nn.Parameter], ctx: DistContext) -> None:
    """Average the gradients of the parameters FSDP does not manage (the replicated fusion)."""
    for p in params:
        if p.grad is not None and not _is_sharded(p):
            dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)
            p.grad.div_(ctx.world_size)


def clip_grad_norm(params: list[nn.Parameter], max_norm: float, ctx: DistContext) -> torch.Tensor:
    """Global gradient-norm clipping over sharded (DTensor) and replicated parameters."""
    if not (ctx.enabled and ctx.sharding == "fsdp"):
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    sharded = torch.zeros((), dtype=torch.float64, device=ctx.device)
    replicated = torch.zeros((), dtype=torch.float64, device=ctx.device)
    for p in params:
        if p.grad is None:
            continue
        if _is_sharded(p.grad):
            sharded += p.grad.to_local().double().pow(2).sum()
        else:
            replicated += p.grad.double().pow(2).sum()
    dist.all_reduce(sharded, op=dist.ReduceOp.SUM)
    total = (sharded + replicated).sqrt()
    coef = (max_norm / (total + 1e-6)).clamp(max=1.0)
    for p in params:
        if p.grad is not None:
            (p.grad.to_local() if _is_sharded(p.grad) else p.grad).mul_(coef.to(p.grad.dtype))
    return total.float()


def full_state_dict(model: nn.Module, ctx: DistContext) -> dict[str, torch.Tensor] | None:
    """The unsharded state dict on rank 0 (None elsewhere; a collective under FSDP)."""
    if ctx.sharding != "fsdp" or not ctx.enabled:
        return {k: v.detach().cpu() for k, v in model.state_dict().items()}
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    state = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    return state if ctx.is_main else None


def optimizer_state(model: nn.Module, optimizer: torch.optim.Optimizer, ctx: DistContext) -> dict | None:
    """The optimizer's state to checkpoint: its `state_dict()`; under FSDP the unsharded state keyed
    by parameter name, on rank 0 (None elsewhere; a collective)."""
    if ctx.sharding != "fsdp" or not ctx.enabled:
        return optimizer.state_dict()
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_optimizer_state_dict

    state = get_optimizer_state_dict(model, optimizer, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    return state if ctx.is_main else None


def load_optimizer_state(model: nn.Module, optimizer: torch.optim.Optimizer, state: dict, ctx: DistContext) -> None:
    """Restore what `optimizer_state` saved; under FSDP every rank keeps the shards of its parameters."""
    if ctx.sharding != "fsdp" or not ctx.enabled:
        optimizer.load_state_dict(state)
        return
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

    set_optimizer_state_dict(model, optimizer, state, options=StateDictOptions(full_state_dict=True))
