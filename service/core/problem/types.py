"""The problem's data types: cells, padded batches of them, allocations and per-user delays.

Shapes use ``B`` scenarios padded to ``N`` users and ``M`` servers. A link is present
where its gain is positive and both ends are real (not padding); absent links carry
exactly zero offload, power and CPU everywhere.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import torch


@dataclass(frozen=True)
class Params:
    """Physical constants of one cell, with the paper's defaults."""

    bandwidth: float = 1.0
    noise_power: float = 1e-9
    cycles_per_bit: float = 1.0
    p_max: float = 1.0

    def __post_init__(self) -> None:
        for name in ("bandwidth", "noise_power", "cycles_per_bit", "p_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"params.{name} must be finite and > 0, got {value}")


@dataclass(frozen=True)
class Scenario:
    """One cell: ``task_size`` [N], ``cpu`` [M], ``gain`` [N, M] (0 = no link)."""

    task_size: torch.Tensor
    cpu: torch.Tensor
    gain: torch.Tensor
    params: Params = field(default_factory=Params)

    @property
    def num_users(self) -> int:
        return int(self.task_size.shape[0])

    @property
    def num_servers(self) -> int:
        return int(self.cpu.shape[0])

    @classmethod
    def from_dense(
        cls,
        task_size: Sequence[float],
        cpu: Sequence[float],
        gain: Sequence[Sequence[float]],
        params: Params | None = None,
    ) -> Scenario:
        """Build from an N×M gain matrix, rows in user order, columns in server order."""
        task = torch.as_tensor(task_size, dtype=torch.float64).reshape(-1)
        capacity = torch.as_tensor(cpu, dtype=torch.float64).reshape(-1)
        gains = torch.as_tensor(gain, dtype=torch.float64).reshape(task.shape[0], capacity.shape[0])
        return cls(task, capacity, gains.clamp(min=0.0), params or Params())

    @classmethod
    def from_links(
        cls,
        task_size: Sequence[float],
        cpu: Sequence[float],
        links: Iterable[tuple[int, int, float]],
        params: Params | None = None,
    ) -> Scenario:
        """Build from ``(user index, server index, gain)`` triples; unlisted pairs have no link."""
        task = torch.as_tensor(task_size, dtype=torch.float64).reshape(-1)
        capacity = torch.as_tensor(cpu, dtype=torch.float64).reshape(-1)
        gains = torch.zeros(task.shape[0], capacity.shape[0], dtype=torch.float64)
        for user, server, value in links:
            gains[user, server] = max(float(value), 0.0)
        return cls(task, capacity, gains, params or Params())

    def links(self) -> list[tuple[int, int, float]]:
        """The present links as ``(user, server, gain)`` triples."""
        users, servers = torch.nonzero(self.gain > 0, as_tuple=True)
        return [(int(i), int(j), float(self.gain[i, j])) for i, j in zip(users, servers)]

    def as_batch(self) -> Batch:
        return collate([self])


@dataclass(frozen=True)
class Batch:
    """Padded scenarios: ``task_size`` [B, N], ``cpu`` [B, M], ``gain`` [B, N, M].

    Parameters are per scenario, each a [B] tensor. Padded users and servers have zero
    task size, CPU and gain, and are excluded by ``user_mask`` [B, N] and ``server_mask`` [B, M].
    """

    task_size: torch.Tensor
    cpu: torch.Tensor
    gain: torch.Tensor
    user_mask: torch.Tensor
    server_mask: torch.Tensor
    bandwidth: torch.Tensor
    noise_power: torch.Tensor
    cycles_per_bit: torch.Tensor
    p_max: torch.Tensor

    @property
    def link_mask(self) -> torch.Tensor:
        """[B, N, M] bool: the links that exist."""
        return (self.gain > 0) & self.user_mask.unsqueeze(-1) & self.server_mask.unsqueeze(-2)

    @property
    def size(self) -> int:
        return int(self.task_size.shape[0])

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Batch:
        def move(tensor: torch.Tensor) -> torch.Tensor:
            if tensor.dtype == torch.bool:
                return tensor.to(device=device)
            return tensor.to(device=device, dtype=dtype)

        return Batch(*(move(getattr(self, name)) for name in _BATCH_FIELDS))

    def scenario(self, index: int) -> Scenario:
        """Unpad scenario ``index`` back into a :class:`Scenario`."""
        users = self.user_mask[index]
        servers = self.server_mask[index]
        params = Params(
            float(self.bandwidth[index]),
            float(self.noise_power[index]),
            float(self.cycles_per_bit[index]),
            float(self.p_max[index]),
        )
        return Scenario(
            self.task_size[index][users], self.cpu[index][servers], self.gain[index][users][:, servers], params
        )


_BATCH_FIELDS = (
    "task_size",
    "cpu",
    "gain",
    "user_mask",
    "server_mask",
    "bandwidth",
    "noise_power",
    "cycles_per_bit",
    "p_max",
)


def collate(scenarios: Sequence[Scenario], dtype: torch.dtype = torch.float64) -> Batch:
    """Pad scenarios of different sizes into one :class:`Batch`."""
    if not scenarios:
        raise ValueError("cannot collate an empty list of scenarios")
    size = len(scenarios)
    users = max(s.num_users for s in scenarios)
    servers = max(s.num_servers for s in scenarios)
    task = torch.zeros(size, users, dtype=dtype)
    cpu = torch.zeros(size, servers, dtype=dtype)
    gain = torch.zeros(size, users, servers, dtype=dtype)
    user_mask = torch.zeros(size, users, dtype=torch.bool)
    server_mask = torch.zeros(size, servers, dtype=torch.bool)
    for b, s in enumerate(scenarios):
        n, m = s.num_users, s.num_servers
        task[b, :n] = s.task_size
        cpu[b, :m] = s.cpu
        gain[b, :n, :m] = s.gain
        user_mask[b, :n] = True
        server_mask[b, :m] = True

    def param(name: str) -> torch.Tensor:
        return torch.tensor([getattr(s.params, name) for s in scenarios], dtype=dtype)

    return Batch(
        task,
        cpu,
        gain,
        user_mask,
        server_mask,
        param("bandwidth"),
        param("noise_power"),
        param("cycles_per_bit"),
        param("p_max"),
    )


@dataclass(frozen=True)
class Allocation:
    """Per-link decisions, each shaped like the gain tensor ([N, M] or [B, N, M]).

    ``offload`` is the proportion x_ij, ``power`` the transmit power p_ij and ``cpu_share``
    the absolute CPU f_ij that server j gives user i's subtask.
    """

    offload: torch.Tensor
    power: torch.Tensor
    cpu_share: torch.Tensor

    def scenario(self, batch: Batch, index: int) -> Allocation:
        """Unpad allocation ``index`` of a batched allocation."""
        users = batch.user_mask[index]
        servers = batch.server_mask[index]
        return Allocation(*(t[index][users][:, servers] for t in (self.offload, self.power, self.cpu_share)))

    def batched(self) -> Allocation:
        """Add a leading batch dimension to a single-scenario allocation."""
        return Allocation(self.offload.unsqueeze(0), self.power.unsqueeze(0), self.cpu_share.unsqueeze(0))


@dataclass(frozen=True)
class UserDelays:
    """Per-user delay parts, [B, N]; padded users are 0."""

    transmission: torch.Tensor
    computing: torch.Tensor
    user_mask: torch.Tensor

    @property
    def total_per_user(self) -> torch.Tensor:
        return self.transmission + self.computing

    def mean(self) -> torch.Tensor:
        """[B] mean over real users of D_i: the number the paper's tables report."""
        return self.total().div(self.user_mask.sum(-1).clamp(min=1))

    def total(self) -> torch.Tensor:
        """[B] sum over users of D_i."""
        return self.total_per_user.masked_fill(~self.user_mask, 0.0).sum(-1)

    def max(self) -> torch.Tensor:
        """[B] worst user's delay."""
        return self.total_per_user.masked_fill(~self.user_mask, -math.inf).amax(-1)


def per_scenario(values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Broadcast a [B] parameter against a [B, N, M] or [B, N] tensor."""
    return values.reshape(values.shape + (1,) * (like.dim() - 1))


def best_link(batch: Batch) -> torch.Tensor:
    """[B, N] index of every user's strongest link."""
    return batch.gain.masked_fill(~batch.link_mask, -1.0).argmax(-1)


def one_hot_association(batch: Batch, server: torch.Tensor) -> torch.Tensor:
    """[B, N, M] offload 1 on the chosen server of each real user, 0 elsewhere."""
    offload = torch.zeros_like(batch.gain)
    offload.scatter_(-1, server.unsqueeze(-1), 1.0)
    return offload * batch.link_mask
