"""Data-parallel pre-training under torchrun (PyTorch DDP: gloo on CPU, NCCL on GPU).

`torchrun --nproc-per-node N -m limode pretrain ...` starts N processes with RANK / WORLD_SIZE set;
`limode pretrain` then joins the process group (gloo for CPU tensors, NCCL for CUDA ones), and `pretrain` wraps the policy in
DistributedDataParallel. Every rank draws the same global batch (same seed, same permutation) and
trains on its share of the rows; the loss is normalised by the global number of valid timesteps,
so the averaged gradient is the single-process gradient of that global batch, and the loss curve
and weights match one process at the same batch size up to float summation order. Rank 0 makes
the demonstrations first (the others wait, then read them), logs, and writes the checkpoint.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from datetime import timedelta

import torch
import torch.distributed as dist


def launched() -> bool:
    """Whether this process was started by torchrun (or another launcher) with several ranks."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def active() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def rank() -> int:
    return dist.get_rank() if active() else 0


def world() -> int:
    return dist.get_world_size() if active() else 1


def init() -> None:
    """Join the process group torchrun set up (NCCL when this rank has a GPU, else gloo)."""
    if not launched() or dist.is_initialized():
        return
    backend = "gloo"  # CPU tensors (device=cpu)
    if torch.cuda.is_available():  # CUDA tensors through NCCL (device=cuda: each rank on its LOCAL_RANK's GPU)
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        backend = "cpu:gloo,cuda:nccl"
    # rank 0 may record demos for a long while before the others' first collective
    dist.init_process_group(backend, timeout=timedelta(hours=3))


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    if active():
        dist.barrier()


@contextmanager
def rank_zero_first():
    """Rank 0 runs the block before the others (e.g. writes files they then read)."""
    if rank() != 0:
        barrier()
    try:
        yield
    finally:
        if rank() == 0:
            barrier()


def shard(idx, r: int | None = None, n: int | None = None):
    """This rank's rows of a global batch of indices."""
    r, n = rank() if r is None else r, world() if n is None else n
    if len(idx) < n:
        raise ValueError(f"a global batch of {len(idx)} rows cannot be split over {n} ranks; "
                         f"raise pretrain.batch_size to at least {n}")
    return idx[r::n]


def all_sum(x: torch.Tensor) -> torch.Tensor:
    """The sum over ranks (a copy; x itself is left as it is)."""
    if not active():
        return x.clone()
    y = x.detach().clone()
    dist.all_reduce(y)
    return y
