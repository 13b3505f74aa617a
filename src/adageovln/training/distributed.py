"""Multi-process training through torch.distributed (launched by torchrun, or one process).

- Data parallel: `DistContext.wrap` puts the model in DistributedDataParallel (gloo on CPU, nccl
  on CUDA). Each optimizer step consumes one *global* batch; rank r takes its contiguous slice, and
  the loop scales each rank's loss so that the averaged gradient equals the single-process
  gradient of the same global batch (see `training.loop`).
- Sharded (the `full` preset on GPUs): `shard_fsdp` applies FSDP2 (`torch.distributed.fsdp.fully_shard`)
  to every decoder layer and vision block and then to the root, with bf16 parameters / fp32
  gradient reduction; checkpoints then gather full state dicts on rank 0
  (`torch.distributed.checkpoint.state_dict`). The paper's setting is 8 GPUs on R2R + RxR:
  `torchrun --nproc_per_node 8 -m adageovln.cli train --preset full --sharding fsdp ...`.
"""

from __future__ import annotations

import contextlib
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
    if ctx.enabled and dist.is_initialized():
        dist.destroy_process_group()


def _shard_units(model: nn.Module) -> list[nn.Module]:
    """Transformer blocks to shard one by one: the VLM's decoder layers and vision blocks."""
    units: list[nn.Module] = []
    vlm = getattr(model, "vlm", None)
    if vlm is not None:
        units += list(vlm.model.language_model.layers)
        units += list(getattr(vlm.model.visual, "blocks", []))
    return units


def shard_fsdp(model: nn.Module, ctx: DistContext) -> nn.Module:
    """FSDP2 over the policy: each decoder layer / vision block is one shard unit, then the root.
    bf16 compute parameters with fp32 gradient reduction on CUDA; fp32 on CPU (gloo)."""
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    mp = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32) if ctx.device.type == "cuda" else MixedPrecisionPolicy()
    for unit in _shard_units(model):
        fully_shard(unit, mp_policy=mp)
    fully_shard(model, mp_policy=mp)
    return model


def full_state_dict(model: nn.Module, ctx: DistContext) -> dict[str, torch.Tensor] | None:
    """The unsharded state dict on rank 0 (None elsewhere); a plain state dict without sharding."""
    if ctx.sharding != "fsdp" or not ctx.enabled:
        return {k: v.detach().cpu() for k, v in model.state_dict().items()}
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    state = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    return state if ctx.is_main else None
