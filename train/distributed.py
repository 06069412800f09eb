"""Training on several processes under torchrun: the process group, each process's share of a batch, rank 0's I/O.

One process (no torchrun) is the world of size 1 and every helper here is then a no-op, so the training loops
read the same with and without it. Under ``torchrun --nproc-per-node N`` (environment ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT``) :func:`setup` joins the process group: gloo on CPU, nccl on CUDA
(process ``LOCAL_RANK`` takes ``cuda:LOCAL_RANK``). The model is wrapped in DistributedDataParallel
(:func:`wrap`), which averages the gradients of the ranks' shares; with equal shares that is the gradient of the
mean over the global batch. Batch norm keeps per-process statistics (DDP's default; one process putting its
batch through in the same parts with ``accum`` computes the same steps), and DDP broadcasts rank 0's running
statistics at every forward.

Batches: the loops keep one epoch order (a permutation, saved for resume) and a global position in it; each rank
takes its part through :class:`torch.utils.data.DistributedSampler` over that order (:func:`epoch_share`), i.e.
the rows ``rank, rank + W, ...`` of every global batch, so N processes at a global batch B see exactly the scenes
one process sees at batch B.
"""

from __future__ import annotations

import os
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Dist:
    """This process's place in the run: rank, world size, local rank (its GPU), torch device."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @property
    def on(self) -> bool:
        """Several processes (a process group is up)."""
        return self.world > 1

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes checkpoints, logs and progress bars."""
        return self.rank == 0


def setup(device: str = "cpu") -> Dist:
    """Join torchrun's process group if ``WORLD_SIZE`` > 1 (gloo on CPU, nccl on CUDA); else one process.

    ``device``: ``cpu`` or ``cuda`` (``cuda:K`` is taken as ``cuda``: under torchrun each process uses
    ``cuda:LOCAL_RANK``). On CPU the torch threads are shared out among the processes on this machine."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(device=device)
    import torch.distributed as dist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    cuda = device.startswith("cuda")
    if cuda:
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    else:
        per_node = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // per_node))
    if not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo")
    return Dist(rank=rank, world=world, local_rank=local, device=device)


def teardown(d: Dist) -> None:
    """Leave the process group (after every rank is done)."""
    if d.on:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()


def wrap(model: torch.nn.Module, d: Dist) -> torch.nn.Module:
    """The module the loop calls forward on: DistributedDataParallel around ``model`` when several processes run,
    else ``model`` itself. Checkpoints keep saving the unwrapped model."""
    if not d.on:
        return model
    from torch.nn.parallel import DistributedDataParallel as DDP

    if d.device.startswith("cuda"):
        return DDP(model, device_ids=[d.local_rank])
    return DDP(model)


def epoch_share(perm: np.ndarray, d: Dist) -> np.ndarray:
    """(ceil(N / W),) int64: this rank's part of the epoch order ``perm`` ((N,) int64 scene indices), from a
    DistributedSampler without shuffling (the order is the loop's own), padded as the sampler pads."""
    if not d.on:
        return perm
    from torch.utils.data import DistributedSampler

    sampler = DistributedSampler(range(len(perm)), num_replicas=d.world, rank=d.rank, shuffle=False)
    return perm[np.fromiter(iter(sampler), dtype=np.int64)]


def check_batch(batch: int, d: Dist, accum: int = 1) -> int:
    """The rows one process puts through per step (``batch`` / world); refuses a batch that does not split
    into ``world`` x ``accum`` equal parts."""
    if batch % (d.world * accum):
        raise ValueError(
            f"--batch {batch} does not split into {d.world} processes x {accum} accumulation steps; "
            f"give a multiple of {d.world * accum}"
        )
    return batch // d.world


def any_rank(flag: bool, d: Dist) -> bool:
    """True if ``flag`` is true on any rank (every rank calls this at the same step: a stop all agree on)."""
    if not d.on:
        return flag
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0], device=d.device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def no_sync(net: torch.nn.Module, last: bool):
    """Skip DDP's gradient all-reduce on every accumulation step but the last."""
    if last or not hasattr(net, "no_sync"):
        return nullcontext()
    return net.no_sync()


def autocast(d: Dist, enabled: bool):
    """Mixed precision on CUDA (bfloat16 where the GPU has it, else float16 with a scaler); a no-op on CPU."""
    if not enabled or not d.device.startswith("cuda"):
        return nullcontext()
    dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.autocast("cuda", dtype=dtype)


def grad_scaler(d: Dist, enabled: bool):
    """A GradScaler for float16 autocast on CUDA; None where none is needed (CPU, bfloat16, off)."""
    if not enabled or not d.device.startswith("cuda") or torch.cuda.is_bf16_supported():
        return None
    return torch.amp.GradScaler("cuda")
