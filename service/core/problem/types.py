"""The problem's data types, as edge lists: scenarios, batches of them, allocations.

A scenario is one MEC cell: N users with task sizes (and optionally a local CPU), M
servers with CPU capacities, and E links (user, server, gain > 0). Absent pairs are simply
not listed, so every tensor is linear in users, servers and links, never N x M.

A :class:`Batch` concatenates scenarios: users, servers and links of scenario b follow
those of scenario b - 1, link ends are *global* indices into the batch's users and
servers, and ``user_scenario`` / ``server_scenario`` / ``link_scenario`` say which
scenario each belongs to. A single scenario is a batch of one. Links are sorted by
(scenario, user, server), so each user's links are contiguous.

Shapes: U users, S servers, E links and B scenarios in the batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from service.core.params import Params

# A user's choice when it computes its whole task on its own device instead of a link.
LOCAL = -1


def stable_order(key: torch.Tensor) -> torch.Tensor | None:
    """[E] int64 keys → the stable sorting permutation, or None when they are already in order:
    the common case (controllers list links user by user), where one O(E) comparison saves
    a sort that costs milliseconds at 10^4-10^5 links."""
    if key.shape[0] < 2 or bool((key[1:] >= key[:-1]).all()):
        return None
    return torch.argsort(key, stable=True)


def _vector(values: Sequence[float] | torch.Tensor, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.as_tensor(values, dtype=dtype).reshape(-1)


@dataclass(frozen=True)
class Scenario:
    """One cell: ``task_size`` [N] > 0, ``cpu`` [M] > 0, ``local_cpu`` [N] >= 0 (0: the
    device cannot compute), and links ``link_user`` [E], ``link_server`` [E] (int64
    indices) with ``gain`` [E] > 0, sorted by (user, server) with no repeated pair.

    Every user must have at least one link or a local CPU (the API removes unserved users
    before building a scenario). Use :meth:`from_links` or :meth:`from_dense` to build one:
    they sort, drop zero gains and check.
    """

    task_size: torch.Tensor
    cpu: torch.Tensor
    link_user: torch.Tensor
    link_server: torch.Tensor
    gain: torch.Tensor
    local_cpu: torch.Tensor
    params: Params = field(default_factory=Params)

    @property
    def num_users(self) -> int:
        return int(self.task_size.shape[0])

    @property
    def num_servers(self) -> int:
        return int(self.cpu.shape[0])

    @property
    def num_links(self) -> int:
        return int(self.gain.shape[0])

    @classmethod
    def from_links(
        cls,
        task_size: Sequence[float] | torch.Tensor,
        cpu: Sequence[float] | torch.Tensor,
        link_user: Sequence[int] | torch.Tensor,
        link_server: Sequence[int] | torch.Tensor,
        gain: Sequence[float] | torch.Tensor,
        params: Params | None = None,
        local_cpu: Sequence[float] | torch.Tensor | None = None,
    ) -> Scenario:
        """Build from parallel link arrays; links with gain <= 0 are dropped, the rest sorted."""
        task = _vector(task_size)
        capacity = _vector(cpu)
        users = _vector(link_user, torch.int64)
        servers = _vector(link_server, torch.int64)
        gains = _vector(gain)
        local = torch.zeros_like(task) if local_cpu is None else _vector(local_cpu)
        keep = gains > 0
        users, servers, gains = users[keep], servers[keep], gains[keep]
        order = stable_order(users * max(capacity.shape[0], 1) + servers)
        if order is not None:
            users, servers, gains = users[order], servers[order], gains[order]
        scenario = cls(task, capacity, users, servers, gains, local, params or Params())
        scenario.check()
        return scenario

    @classmethod
    def from_dense(
        cls,
        task_size: Sequence[float] | torch.Tensor,
        cpu: Sequence[float] | torch.Tensor,
        gain: Sequence[Sequence[float]] | torch.Tensor,
        params: Params | None = None,
        local_cpu: Sequence[float] | torch.Tensor | None = None,
    ) -> Scenario:
        """Build from an N x M gain matrix (0 = no link), rows in user order."""
        task = _vector(task_size)
        capacity = _vector(cpu)
        matrix = torch.as_tensor(gain, dtype=torch.float64).reshape(task.shape[0], capacity.shape[0])
        users, servers = torch.nonzero(matrix > 0, as_tuple=True)
        return cls.from_links(task, capacity, users, servers, matrix[users, servers], params, local_cpu)

    def check(self) -> None:
        """Raise ValueError unless the invariants of the class docstring hold."""
        n, m, e = self.num_users, self.num_servers, self.num_links
        if self.local_cpu.shape != (n,):
            raise ValueError(f"local_cpu has shape {tuple(self.local_cpu.shape)}, expected ({n},)")
        if not (self.link_user.shape == self.link_server.shape == (e,)):
            raise ValueError("link_user, link_server and gain must have the same length")
        if e and (
            int(self.link_user.min()) < 0
            or int(self.link_user.max()) >= n
            or int(self.link_server.min()) < 0
            or int(self.link_server.max()) >= m
        ):
            raise ValueError("a link names a user or server that does not exist")
        key = self.link_user * max(m, 1) + self.link_server
        if e > 1 and not bool((key[1:] > key[:-1]).all()):
            raise ValueError("links must be sorted by (user, server) without repeated pairs")
        if not bool((self.gain > 0).all()):
            raise ValueError("every listed link needs a positive gain")
        linked = torch.zeros(n, dtype=torch.bool)
        linked[self.link_user] = True
        if not bool((linked | (self.local_cpu > 0)).all()):
            raise ValueError("every user needs a link or a local CPU")

    def dense_gain(self) -> torch.Tensor:
        """[N, M] gain matrix, 0 where there is no link (for small cells and the paper's code)."""
        matrix = torch.zeros(self.num_users, self.num_servers, dtype=self.gain.dtype)
        matrix[self.link_user, self.link_server] = self.gain
        return matrix

    def as_batch(self) -> Batch:
        return collate([self])


@dataclass(frozen=True)
class Batch:
    """Scenarios concatenated (see the module docstring). Per user: ``task_size``,
    ``local_cpu``, ``user_scenario`` [U]; per server: ``cpu``, ``server_scenario`` [S]; per
    link: ``link_user``, ``link_server`` (global indices), ``gain``, ``link_scenario`` [E];
    per scenario: ``bandwidth``, ``noise_power``, ``cycles_per_bit``, ``p_max`` [B] and the
    offsets ``user_offsets`` [B + 1], ``server_offsets`` [B + 1], ``link_offsets`` [B + 1].
    """

    task_size: torch.Tensor
    cpu: torch.Tensor
    local_cpu: torch.Tensor
    link_user: torch.Tensor
    link_server: torch.Tensor
    gain: torch.Tensor
    user_scenario: torch.Tensor
    server_scenario: torch.Tensor
    link_scenario: torch.Tensor
    bandwidth: torch.Tensor
    noise_power: torch.Tensor
    cycles_per_bit: torch.Tensor
    p_max: torch.Tensor
    user_offsets: torch.Tensor
    server_offsets: torch.Tensor
    link_offsets: torch.Tensor

    @property
    def num_scenarios(self) -> int:
        return int(self.bandwidth.shape[0])

    @property
    def num_users(self) -> int:
        return int(self.task_size.shape[0])

    @property
    def num_servers(self) -> int:
        return int(self.cpu.shape[0])

    @property
    def num_links(self) -> int:
        return int(self.gain.shape[0])

    @property
    def has_local(self) -> torch.Tensor:
        """[U] bool: the user's device can compute."""
        return self.local_cpu > 0

    def per_link(self, values: torch.Tensor) -> torch.Tensor:
        """A per-scenario [B] tensor broadcast to every link [E]."""
        return values[self.link_scenario]

    def per_user(self, values: torch.Tensor) -> torch.Tensor:
        """A per-scenario [B] tensor broadcast to every user [U]."""
        return values[self.user_scenario]

    def per_server(self, values: torch.Tensor) -> torch.Tensor:
        """A per-scenario [B] tensor broadcast to every server [S]."""
        return values[self.server_scenario]

    def params(self, index: int) -> Params:
        return Params(
            float(self.bandwidth[index]),
            float(self.noise_power[index]),
            float(self.cycles_per_bit[index]),
            float(self.p_max[index]),
        )

    def scenario(self, index: int) -> Scenario:
        """Scenario ``index`` on its own, with local indices."""
        u0, u1 = int(self.user_offsets[index]), int(self.user_offsets[index + 1])
        s0, s1 = int(self.server_offsets[index]), int(self.server_offsets[index + 1])
        e0, e1 = int(self.link_offsets[index]), int(self.link_offsets[index + 1])
        return Scenario(
            self.task_size[u0:u1],
            self.cpu[s0:s1],
            self.link_user[e0:e1] - u0,
            self.link_server[e0:e1] - s0,
            self.gain[e0:e1],
            self.local_cpu[u0:u1],
            self.params(index),
        )

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Batch:
        """Floating tensors cast to ``dtype`` (indices keep int64), all moved to ``device``."""
        values = {}
        for name in self.__dataclass_fields__:
            tensor = getattr(self, name)
            floating = tensor.is_floating_point()
            values[name] = tensor.to(device=device, dtype=dtype if floating else None)
        return Batch(**values)


def _offsets(counts: list[int]) -> torch.Tensor:
    offsets = torch.zeros(len(counts) + 1, dtype=torch.int64)
    offsets[1:] = torch.cumsum(torch.tensor(counts, dtype=torch.int64), 0)
    return offsets


def collate(scenarios: Sequence[Scenario]) -> Batch:
    """Concatenate scenarios into one :class:`Batch` (no padding)."""
    if not scenarios:
        raise ValueError("cannot collate an empty list of scenarios")
    users = _offsets([s.num_users for s in scenarios])
    servers = _offsets([s.num_servers for s in scenarios])
    links = _offsets([s.num_links for s in scenarios])
    index = torch.arange(len(scenarios))

    def param(name: str) -> torch.Tensor:
        return torch.tensor([getattr(s.params, name) for s in scenarios], dtype=torch.float64)

    if len(scenarios) == 1:
        only = scenarios[0]
        return Batch(
            only.task_size,
            only.cpu,
            only.local_cpu,
            only.link_user,
            only.link_server,
            only.gain,
            torch.zeros(only.num_users, dtype=torch.int64),
            torch.zeros(only.num_servers, dtype=torch.int64),
            torch.zeros(only.num_links, dtype=torch.int64),
            param("bandwidth"),
            param("noise_power"),
            param("cycles_per_bit"),
            param("p_max"),
            users,
            servers,
            links,
        )
    link_scenario = torch.repeat_interleave(index, links[1:] - links[:-1])
    return Batch(
        task_size=torch.cat([s.task_size for s in scenarios]),
        cpu=torch.cat([s.cpu for s in scenarios]),
        local_cpu=torch.cat([s.local_cpu for s in scenarios]),
        link_user=torch.cat([s.link_user for s in scenarios]) + users[link_scenario],
        link_server=torch.cat([s.link_server for s in scenarios]) + servers[link_scenario],
        gain=torch.cat([s.gain for s in scenarios]),
        user_scenario=torch.repeat_interleave(index, users[1:] - users[:-1]),
        server_scenario=torch.repeat_interleave(index, servers[1:] - servers[:-1]),
        link_scenario=link_scenario,
        bandwidth=param("bandwidth"),
        noise_power=param("noise_power"),
        cycles_per_bit=param("cycles_per_bit"),
        p_max=param("p_max"),
        user_offsets=users,
        server_offsets=servers,
        link_offsets=links,
    )


@dataclass(frozen=True)
class Allocation:
    """Decisions of a scenario or batch: per link ``offload`` x_ij, ``power`` p_ij and
    ``cpu_share`` f_ij (absolute cycles/s that server j gives user i's subtask), each [E];
    per user ``local_offload`` x_i0 [U], the share computed on the device (0 without a
    local CPU). Feasible means x >= 0 with sum_j x_ij + x_i0 = 1, p >= 0 with
    sum_j p_ij <= p_max, f >= 0 with sum_i f_ij <= f_j, and a finite delay.
    """

    offload: torch.Tensor
    power: torch.Tensor
    cpu_share: torch.Tensor
    local_offload: torch.Tensor

    def scenario(self, batch: Batch, index: int) -> Allocation:
        """The part of a batch allocation that belongs to scenario ``index``."""
        if batch.num_scenarios == 1 and index == 0:  # the whole of it (what four slices would view)
            return self
        u0, u1 = int(batch.user_offsets[index]), int(batch.user_offsets[index + 1])
        e0, e1 = int(batch.link_offsets[index]), int(batch.link_offsets[index + 1])
        return Allocation(self.offload[e0:e1], self.power[e0:e1], self.cpu_share[e0:e1], self.local_offload[u0:u1])

    def to(self, dtype: torch.dtype = torch.float64) -> Allocation:
        """Detached CPU tensors of ``dtype``: the allocation itself when it already is that
        (the serving path converts an answer on its way to the check more than once)."""
        tensors = (self.offload, self.power, self.cpu_share, self.local_offload)
        if all(t.dtype == dtype and t.device.type == "cpu" and not t.requires_grad for t in tensors):
            return self
        return Allocation(*(t.detach().to("cpu", dtype) for t in tensors))
