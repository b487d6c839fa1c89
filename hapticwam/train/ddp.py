"""Distributed data parallel under ``torchrun``, with no code change in callers.

``torchrun --nproc_per_node N ...`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR`` and ``MASTER_PORT``; :func:`setup_distributed` reads them and initialises the
process group (NCCL when CUDA is available, gloo on the CPU).  Without them (a plain
``python`` run) everything is single-process: :func:`wrap` returns the model unchanged and
the collective helpers are no-ops.

Data order: :func:`step_rng` / :func:`step_generator` give a generator seeded by
``(seed, rank, step)``, so each rank draws its own batch for a step, and a resumed run draws
exactly the batches an uninterrupted one would.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel


@dataclass(frozen=True)
class DistInfo:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str | None          # None when single-process

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        return int(raw)
    except ValueError:
        raise RuntimeError(f"environment variable {name}={raw!r} is not an integer (torchrun sets it)") from None


def env_info() -> tuple[int, int, int]:
    """``(rank, world_size, local_rank)`` from torchrun's environment (0, 1, 0 without it)."""
    rank, world, local = _env_int("RANK", 0), _env_int("WORLD_SIZE", 1), _env_int("LOCAL_RANK", 0)
    if world < 1 or not 0 <= rank < world:
        raise RuntimeError(f"inconsistent torchrun environment: RANK={rank}, WORLD_SIZE={world}")
    return rank, world, local


def setup_distributed(device: str | torch.device | None = None) -> DistInfo:
    """Initialise the process group if ``WORLD_SIZE > 1`` (idempotent) and pick this rank's device.

    ``device`` overrides the default (``cuda:LOCAL_RANK`` when CUDA is available, else the CPU).
    """
    rank, world, local = env_info()
    if device is None:
        device = torch.device(f"cuda:{local}") if torch.cuda.is_available() else torch.device("cpu")
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world == 1:
        return DistInfo(rank, world, local, device, None)
    backend = "nccl" if device.type == "cuda" else "gloo"
    if not dist.is_initialized():
        for var in ("MASTER_ADDR", "MASTER_PORT"):
            if var not in os.environ:
                raise RuntimeError(f"WORLD_SIZE={world} but {var} is not set: launch with torchrun "
                                   f"(or set MASTER_ADDR / MASTER_PORT)")
        kw = {"device_id": device} if device.type == "cuda" else {}
        dist.init_process_group(backend=backend, init_method="env://", rank=rank, world_size=world, **kw)
    return DistInfo(rank, world, local, device, dist.get_backend())


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def get_rank() -> int:
    """This process's rank: from the process group once initialised, else from torchrun's RANK."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank()
    return env_info()[0]


def get_world_size() -> int:
    return dist.get_world_size() if is_distributed() else 1


def is_main() -> bool:
    """True on rank 0 (and in a single-process run): the rank that writes files and logs."""
    return get_rank() == 0


def wrap(model: nn.Module, info: DistInfo | None = None, find_unused_parameters: bool = False) -> nn.Module:
    """``DistributedDataParallel(model)`` when the process group spans > 1 rank, else ``model``.

    The model must already be on this rank's device.  Pass ``find_unused_parameters=True`` for a
    model whose steps leave some trainable parameters out of the loss (DDP's error message
    says so when it is needed; the flag costs a graph traversal per update).
    """
    if not is_distributed():
        return model
    info = info or setup_distributed()
    ids = [info.device.index] if info.device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids, find_unused_parameters=find_unused_parameters)


def unwrap(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, DistributedDataParallel) else model


def barrier() -> None:
    if is_distributed():
        dist.barrier()


def all_gather_object(obj) -> list:
    """Every rank's ``obj`` (in rank order); ``[obj]`` when single-process."""
    if not is_distributed():
        return [obj]
    out = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj, src: int = 0):
    """``obj`` of rank ``src`` on every rank."""
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def rank_seed(seed: int, rank: int | None = None) -> int:
    """A per-rank seed (distinct ranks draw distinct data; rank 0 keeps ``seed``'s stream)."""
    rank = get_rank() if rank is None else rank
    return int(np.random.SeedSequence([int(seed), int(rank)]).generate_state(1, np.uint64)[0] >> 1)


def step_rng(seed: int, step: int, rank: int | None = None) -> np.random.Generator:
    """numpy generator for the batch of global ``step`` on ``rank`` (deterministic, resumable)."""
    rank = get_rank() if rank is None else rank
    return np.random.default_rng([int(seed), int(rank), int(step)])


def step_generator(seed: int, step: int, rank: int | None = None) -> torch.Generator:
    """torch CPU generator for the batch of global ``step`` on ``rank``."""
    return torch.Generator().manual_seed(int(step_rng(seed, step, rank).integers(0, 2**62)))


def cleanup() -> None:
    """Destroy the process group (call once at the end of a torchrun entry point)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
