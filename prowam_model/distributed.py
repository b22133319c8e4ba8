"""torch.distributed helpers shared by the trainers (stage 1 ``train_progress``, stage 2 ``train_wam``).

Launch any trainer with torchrun; every process reads ``RANK``, ``LOCAL_RANK``,
``WORLD_SIZE`` and ``MASTER_ADDR``/``MASTER_PORT`` from the environment::

    torchrun --standalone --nproc_per_node 2 -m prowam_cli train DS --stage progress --out RUN

Without ``WORLD_SIZE`` (a plain ``prowam train``) every helper here is a no-op for one
process: rank 0 of a world of 1, gathers return their input, reductions their input.

Data-parallel convention (what makes N processes equal one process on the global batch):

- each rank holds a contiguous block of the global batch (``shard_rows``) and all ranks'
  blocks in rank order are exactly the single-process batch;
- a loss averaged over valid frames is ``global_masked_mean(values, keep)``: its value
  is the mean over the valid frames of the *global* batch on every rank, and its
  gradient on a rank is that rank's share (its frames' sum over the global count), so
  the shares' gradients summed over ranks are the gradient of the global-batch loss;
- losses that compare frames across the batch (InfoNCE) see the other ranks' frames
  through ``all_gather_cat``, which is differentiable: each rank's frames also get the
  gradient of the other ranks' anchors, through the backward all-to-all;
- ``DistributedDataParallel`` *averages* gradients over ranks, so multiply the loss by
  ``grad_scale()`` (= world size) before ``backward()``: the average of
  ``world * share_r`` gradients is their sum, the global-batch gradient. After the
  all-reduce every rank holds the same gradient, so clipping and the optimizer step
  stay identical across ranks.

Rank 0 alone writes checkpoints and logs (``on_main``, ``run_on_main``); every rank reads
the same checkpoint on resume.
"""

from __future__ import annotations

import datetime
import logging
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

logger = logging.getLogger(__name__)

DEFAULT_TIMEOUT = datetime.timedelta(minutes=30)  # a rank waiting longer than this on a collective fails


class DistributedError(RuntimeError):
    """A distributed setup that cannot work (bad environment, uneven shards, wrong device)."""


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in the job (``world_size == 1`` when not launched by torchrun)."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    backend: str = ""  # "gloo" | "nccl" | "" (single process)

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


# ----------------------------------------------------------------------------------------
# Process group


def launched() -> bool:
    """True when torchrun (or an equivalent launcher) set ``WORLD_SIZE`` for this process."""
    return "WORLD_SIZE" in os.environ


def init_distributed(device: str | torch.device = "cpu", timeout: datetime.timedelta = DEFAULT_TIMEOUT) -> DistInfo:
    """Join the process group described by torchrun's environment; a no-op without ``WORLD_SIZE``.

    The backend is nccl for CUDA devices and gloo otherwise. Idempotent: a second call
    returns the current group's info. ``WORLD_SIZE=1`` runs as a single process.
    """
    if dist.is_available() and dist.is_initialized():
        return info()
    if not launched():
        return DistInfo()
    try:
        rank, local_rank, world = (int(os.environ[k]) for k in ("RANK", "LOCAL_RANK", "WORLD_SIZE"))
    except (KeyError, ValueError) as err:
        raise DistributedError(f"WORLD_SIZE is set but RANK/LOCAL_RANK are missing or not integers ({err})") from err
    if world == 1:
        return DistInfo()
    backend = "nccl" if torch.device(device).type == "cuda" else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local_rank)
    dist.init_process_group(backend=backend, timeout=timeout)
    logger.info("rank %d/%d (local %d) joined the %s process group", rank, world, local_rank, backend)
    return DistInfo(rank, local_rank, world, backend)


def info() -> DistInfo:
    """This process's rank, local rank, world size and backend."""
    if not (dist.is_available() and dist.is_initialized()):
        return DistInfo()
    return DistInfo(
        dist.get_rank(), int(os.environ.get("LOCAL_RANK", dist.get_rank())), dist.get_world_size(), dist.get_backend()
    )


def rank() -> int:
    """This process's rank; torchrun's ``RANK`` when no group is joined (before init, after shutdown)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank()
    return int(os.environ.get("RANK", "0")) if launched() else 0


def world_size() -> int:
    """Processes in the joined group; 1 when none is joined (collectives are then no-ops)."""
    return info().world_size


def is_main() -> bool:
    """True on rank 0 (and in a single process): the one that writes checkpoints and logs."""
    return rank() == 0


def barrier() -> None:
    """Wait for every rank (no-op in a single process)."""
    if world_size() > 1:
        dist.barrier()


def shutdown() -> None:
    """Leave the process group (no-op when none was joined); call once at the end of a run."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


@contextmanager
def distributed_run(device: str | torch.device = "cpu") -> Iterator[DistInfo]:
    """``init_distributed`` on entry and ``shutdown`` on exit, also when the run fails."""
    owned = not (dist.is_available() and dist.is_initialized())
    try:
        yield init_distributed(device)
    finally:
        if owned:
            shutdown()


def device_for(device: str | torch.device, dist_info: DistInfo | None = None) -> torch.device:
    """The torch device of this rank: ``cuda`` becomes ``cuda:LOCAL_RANK`` under torchrun.

    An explicit index (``cuda:1``) with several processes is refused, since every rank
    would share that one GPU.
    """
    dist_info = info() if dist_info is None else dist_info
    dev = torch.device(device)
    if dev.type != "cuda" or not dist_info.enabled:
        return dev
    if dev.index is not None:
        msg = f"--device {device} names one GPU for {dist_info.world_size} processes; pass --device cuda"
        raise DistributedError(msg)
    return torch.device("cuda", dist_info.local_rank)


# ----------------------------------------------------------------------------------------
# Data sharding


def shard_rows(global_rows: int, dist_info: DistInfo | None = None) -> range:
    """This rank's contiguous block of the ``global_rows`` batch rows (rank r: [r*n, (r+1)*n)).

    All blocks in rank order are the single-process batch, which is what keeps an
    ``all_gather_cat`` of per-row tensors in the single-process order. Equal blocks
    are required (collectives need equal shapes).
    """
    dist_info = info() if dist_info is None else dist_info
    world = dist_info.world_size
    if global_rows % world != 0:
        raise DistributedError(
            f"batch_size = {global_rows} is not divisible by the {world} processes; use a multiple of {world}"
        )
    n = global_rows // world
    return range(dist_info.rank * n, (dist_info.rank + 1) * n)


# ----------------------------------------------------------------------------------------
# Collectives


def all_gather_cat(x: Tensor, dim: int = 0) -> Tensor:
    """Concatenate ``x`` of every rank along ``dim`` in rank order; differentiable.

    Every rank must pass the same shape. The backward pass sums, over ranks, the
    gradients flowing into this rank's slice, so a loss on the gathered tensor trains
    each rank's inputs as in one process. Returns ``x`` itself in a single process.
    """
    if world_size() == 1:
        return x
    from torch.distributed.nn.functional import all_gather

    parts = all_gather(x.contiguous()) if x.requires_grad else _gather_no_grad(x)
    return torch.cat(parts, dim=dim)


def _gather_no_grad(x: Tensor) -> list[Tensor]:
    x = x.contiguous()
    parts = [torch.empty_like(x) for _ in range(world_size())]
    dist.all_gather(parts, x)
    return parts


def all_reduce_sum(x: Tensor) -> Tensor:
    """The sum of ``x`` over ranks, as a new tensor (not differentiable; ``x`` in a single process)."""
    if world_size() == 1:
        return x
    out = x.detach().clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out


def global_masked_mean(values: Tensor, keep: Tensor) -> Tensor:
    """Mean of ``values`` where ``keep`` over the frames of all ranks; 0 when nothing is kept anywhere.

    Value: sum over ranks of the kept values / global count of kept entries, the same on
    every rank and equal to the single-process mean over the global batch. Gradient:
    this rank's share (its kept values / global count); summed over ranks, the gradient
    of the global mean (see the module docstring for DDP's averaging). ``where`` keeps
    NaN/inf of dropped entries out of the gradients, as ``losses._masked_mean`` does.
    """
    keep = keep.to(torch.bool)
    kept = torch.where(keep, values, torch.zeros_like(values))
    count = all_reduce_sum(keep.sum()).clamp(min=1).to(values.dtype)
    share = kept.sum() / count
    if world_size() == 1:
        return share
    total = all_reduce_sum(share.detach())
    return share + (total - share.detach())  # value: global mean; gradient: this rank's share


def grad_scale() -> float:
    """The factor for the loss before ``backward()`` under DDP: the world size (see the module docstring)."""
    return float(world_size())


def broadcast_object[T](obj: T, src: int = 0) -> T:
    """``obj`` of rank ``src`` on every rank (picklable objects; ``obj`` in a single process)."""
    if world_size() == 1:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def run_on_main[T](fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """Run ``fn`` on rank 0 only; every rank returns its result, or raises its exception.

    For setup that must happen once (creating a run directory, refusing a non-empty one):
    an error on rank 0 is re-raised on every rank instead of leaving the others waiting.
    """
    result: tuple[bool, Any] = (True, None)
    if is_main():
        try:
            result = (True, fn(*args, **kwargs))
        except Exception as err:  # re-raised below, on every rank
            result = (False, err)
    ok, value = broadcast_object(result)
    if not ok:
        raise value
    return value


def on_main[T](fn: Callable[..., T], *args: Any, **kwargs: Any) -> T | None:
    """``fn(*args, **kwargs)`` on rank 0, None elsewhere (checkpoint writes, log lines)."""
    return fn(*args, **kwargs) if is_main() else None


# ----------------------------------------------------------------------------------------
# Models


def wrap_ddp(model: nn.Module, device: torch.device, static_graph: bool = False) -> nn.Module:
    """``model`` in DistributedDataParallel when several processes run, else ``model`` itself.

    DDP broadcasts rank 0's parameters at construction, so every rank starts equal.
    ``static_graph=True`` lets parameters go unused (e.g. a head whose objective is
    switched off) as long as the same ones are used every step; their ``.grad`` stays None,
    as in one process.
    """
    if world_size() == 1:
        return model
    device_ids = [device.index] if device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(model, device_ids=device_ids, static_graph=static_graph)


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside DDP (and inside ``torch.compile``'s wrapper), for state dicts and heads."""
    while True:
        if isinstance(model, nn.parallel.DistributedDataParallel):
            model = model.module
        elif hasattr(model, "_orig_mod"):
            model = model._orig_mod  # torch.compile's OptimizedModule
        else:
            return model
