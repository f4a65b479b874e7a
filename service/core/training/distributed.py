"""Data-parallel training: the pure helpers that split a run by rank, and the process group
handle :func:`service.core.training.fit` trains through.

A run of K processes (``torchrun --nproc-per-node=K``) draws each step's data on every rank
from the rank's own seeded stream (a fixed list of scenarios is dealt out by rank instead);
DistributedDataParallel averages the K gradients and every rank takes the same optimiser
step. ``TrainConfig.data_parallel_batch`` says how much each rank draws:

- "split" (the default) keeps the *global* batch of the single-process run and divides it:
  ``batch_size / K`` cells of about ``target_links / K`` links per rank. A config means the
  same steps, cells per step and learning-rate schedule at any K;
- "per-rank": every rank draws a whole batch, so a step sees K times the cells; the same
  cells in K times fewer steps (``--epochs`` counts them so). The learning rate is not scaled.

World size 1 is a no-op everywhere: the same seed, the same config, no process group.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TypeVar

import torch
import torch.distributed as dist

from .config import TrainConfig

T = TypeVar("T")

# Rank r > 0 draws its data from seed + r * this; a large odd stride keeps the ranks of one
# run apart from the nearby seeds of other runs (seed 0 rank 1 is not seed 1 rank 0).
RANK_SEED_STRIDE = 1_000_003


@dataclass(frozen=True)
class World:
    """This process's place in the run: ``rank`` in [0, size), ``local_rank`` on its machine."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    def __post_init__(self) -> None:
        if self.size < 1 or not 0 <= self.rank < self.size:
            raise ValueError(f"need 0 <= rank < size, got rank {self.rank} of {self.size}")

    @classmethod
    def from_env(cls, environ: Mapping[str, str]) -> World:
        """The world torchrun describes in RANK, WORLD_SIZE and LOCAL_RANK; one process without them."""
        if "WORLD_SIZE" not in environ:
            return cls()
        return cls(
            rank=int(environ.get("RANK", "0")),
            size=int(environ["WORLD_SIZE"]),
            local_rank=int(environ.get("LOCAL_RANK", "0")),
        )

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes checkpoints, logs and publishes."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1


def shard(items: Sequence[T], world: World) -> list[T]:
    """This rank's share of ``items``: every ``size``-th one from ``rank`` on. The shards of
    all ranks are disjoint and together hold every item; world size 1 gets them all."""
    return list(items[world.rank :: world.size])


def rank_seed(seed: int, world: World) -> int:
    """The seed of this rank's data stream: rank 0 keeps ``seed`` (so one process is unchanged)."""
    return seed + world.rank * RANK_SEED_STRIDE


def rank_config(config: TrainConfig, world: World) -> TrainConfig:
    """The config one rank draws its part of each step with. With ``data_parallel_batch``
    "split": the per-step cells and links divided by the world size (rounded
    up, so the global batch is at least the single-process one); with "per-rank": the config
    itself (each rank a whole batch). Steps, learning rate and schedule stay: they are global."""
    if not world.distributed or config.data_parallel_batch == "per-rank":
        return config

    def part(value: int) -> int:
        return max(1, math.ceil(value / world.size)) if value > 0 else value

    return dataclasses.replace(
        config,
        batch_size=part(config.batch_size),
        target_links=part(config.target_links),
    )


def threads_per_process(cores: int, world: World) -> int:
    """Torch threads for each of the world's processes on a machine of ``cores`` cores."""
    return max(1, cores // world.size)


def combine_means(parts: Sequence[tuple[Mapping[str, float], int]]) -> dict[str, float]:
    """Means over the union of the shards, from each shard's (means, count); empty shards
    (count 0) add nothing. The result holds the keys of the non-empty shards."""
    total = sum(count for _, count in parts)
    if total == 0:
        raise ValueError("no scenarios in any shard")
    keys = next(means for means, count in parts if count > 0).keys()
    return {key: sum(means[key] * count for means, count in parts if count > 0) / total for key in keys}


def backend_for(device: torch.device) -> str:
    """nccl for CUDA models, gloo for CPU ones."""
    return "nccl" if device.type == "cuda" else "gloo"


class ProcessGroup:
    """The collectives :func:`fit` needs, over the default process group of ``world``; with
    world size 1 each one is the local identity (and no process group has to exist)."""

    def __init__(self, world: World, device: torch.device | None = None) -> None:
        self.world = world
        self.device = device or torch.device("cpu")

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """``model`` in DistributedDataParallel (rank 0's weights broadcast to all), or itself."""
        if not self.world.distributed:
            return model
        from torch.nn.parallel import DistributedDataParallel

        device_ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=device_ids)

    def mean(self, value: float) -> float:
        """The mean of ``value`` over the ranks (a NaN on any rank makes it NaN)."""
        if not self.world.distributed:
            return value
        tensor = torch.tensor([value], dtype=torch.float64, device=self.device)
        dist.all_reduce(tensor)
        return float(tensor) / self.world.size

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is true on any (so all stop at the same step)."""
        if not self.world.distributed:
            return flag
        tensor = torch.tensor([int(flag)], dtype=torch.int64, device=self.device)
        dist.all_reduce(tensor, op=dist.ReduceOp.MAX)
        return bool(tensor)

    def gather(self, value: object) -> list:
        """Every rank's ``value``, in rank order, on every rank (pickled; for small objects)."""
        if not self.world.distributed:
            return [value]
        values: list = [None] * self.world.size
        dist.all_gather_object(values, value)
        return values

    def barrier(self) -> None:
        if self.world.distributed:
            dist.barrier()


def init_process_group(world: World, device: torch.device) -> ProcessGroup:
    """Join torchrun's rendezvous (MASTER_ADDR/PORT from the environment) with the backend of
    ``device``; world size 1 creates nothing."""
    if world.distributed and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend_for(device), rank=world.rank, world_size=world.size)
    return ProcessGroup(world, device)


def close_process_group() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def resume_generator_state(checkpoint: Mapping, world: World) -> torch.Tensor | None:
    """The data-stream state this rank resumes from: its own when the checkpoint was written
    by a run of the same world size, rank 0's ``generator`` for rank 0 otherwise, and None
    (start a fresh stream) for the other ranks of a run resumed at another size."""
    states = checkpoint.get("rank_generators") or []
    if len(states) == world.size:
        return states[world.rank]
    return checkpoint["generator"] if world.is_main else None
