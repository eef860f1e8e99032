"""Data-parallel training over ranks (torch.distributed): which rank this process is, and the
few collective operations the trainer needs.

The reduction is the one DistributedDataParallel performs (the gradients summed over ranks
after backward), done by hand: each training sample is a different graph, so a rank
accumulates the gradients of several samples before one exchange, and parameters of graph
levels a small garment does not reach have no gradient, which DDP's bucketed hooks reject
unless they search every step for unused parameters. One flat all-reduce per optimiser
step has neither problem.

A single process (no ``WORLD_SIZE`` in the environment, or 1) needs no process group: every
operation here is then the identity, so the same trainer code runs alone or under
``torchrun``.
"""
from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch

from pica_ti.errors import PicaError


@dataclass(frozen=True)
class Ranks:
    """This process's place in the run: rank in [0, world), world = number of processes."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """Whether this rank writes the outputs, logs and progress (rank 0)."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


SINGLE = Ranks()


def init_from_env(timeout_minutes: float = 120.0) -> Ranks:
    """Join the process group that ``torchrun`` describes in the environment (``RANK``,
    ``WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``); gloo on CPU, nccl when CUDA is present.
    Returns :data:`SINGLE` without ``WORLD_SIZE`` (or with 1). The timeout covers the longest
    wait of one rank for the others: building a share of the classical-rollout pool."""
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1:
        return SINGLE
    import torch.distributed as dist

    if not dist.is_available():
        raise PicaError("train: WORLD_SIZE > 1 but this torch build has no torch.distributed")
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend, timeout=datetime.timedelta(minutes=timeout_minutes))
    return Ranks(dist.get_rank(), dist.get_world_size())


def shutdown(ranks: Ranks) -> None:
    """Leave the process group (a no-op for a single process)."""
    if ranks.active:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


def barrier(ranks: Ranks) -> None:
    """Wait until every rank reaches this point."""
    if ranks.active:
        import torch.distributed as dist

        dist.barrier()


def all_sum(ranks: Ranks, t: torch.Tensor) -> torch.Tensor:
    """``t`` summed over ranks, in place (returned for chaining)."""
    if ranks.active:
        import torch.distributed as dist

        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def any_rank(ranks: Ranks, flag: bool) -> bool:
    """Whether ``flag`` is true on any rank: a decision every rank must take together (stop
    on a time budget or Ctrl-C), or a collective would wait forever for the rank that left."""
    if not ranks.active:
        return bool(flag)
    return bool(all_sum(ranks, torch.tensor([1.0 if flag else 0.0], dtype=torch.float64)).item() > 0)


def broadcast_parameters(ranks: Ranks, module: torch.nn.Module) -> None:
    """Copy rank 0's parameters and buffers to every rank (as DDP does when it wraps a
    module), so the ranks start from one set of weights whatever their seeds did."""
    if ranks.active:
        import torch.distributed as dist

        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, src=0)


def sum_gradients(ranks: Ranks, params: list) -> None:
    """Sum each parameter's ``.grad`` over ranks with one flat all-reduce. A parameter without
    a gradient on this rank contributes zeros; one without a gradient on every rank keeps
    ``grad = None``, as in a single process, so Adam skips it there too (a zero gradient would
    still move it by its momentum)."""
    if not ranks.active:
        return
    has = [p.grad is not None for p in params]
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params]
                     + [torch.tensor(has, dtype=params[0].dtype)])
    all_sum(ranks, flat)
    counts = flat[-len(params):]
    k = 0
    for i, p in enumerate(params):
        n = p.numel()
        g = flat[k:k + n].view_as(p)
        k += n
        if counts[i] == 0:
            p.grad = None
        elif p.grad is None:
            p.grad = g.clone()
        else:
            p.grad.copy_(g)
