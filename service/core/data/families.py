"""Scenario families: seeded generators of MEC cells for training, benchmarks and tests.

A :class:`Family` draws a cell size from its :class:`Sizes`, builds the cell with one of its
cell models (:class:`PaperCell`: the paper's U(0, 1) draw; :class:`SpatialCell`: users and
servers placed in an area, gains from path loss in SI units) and gives a fraction of the
devices a local CPU. ``family(generator)`` returns one :class:`Scenario`, fully determined by
the generator's state; ``family(generator, num_servers=M)`` fixes the size.

:data:`FAMILIES` names the families with their default ranges, :class:`Mixture` draws one
training group (cells of one family and one size, about ``target_links`` links in all), and
:func:`reference_set` gives each family's fixed seeded cells. The physics is in
docs/MODEL.md ("Scenario families") and :mod:`.radio`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import torch

from service.core.problem.types import Params, Scenario

from . import sampling
from .radio import Radio, RadioRanges

REFERENCE_SEED = 20240917
REFERENCE_COUNT = 12


@dataclass(frozen=True)
class Sizes:
    """Cell sizes: M log-uniform in ``min_servers..max_servers`` (each decade equally often),
    N = round(ratio M) >= 1 with the users-per-server ratio uniform in [min_ratio, max_ratio],
    or one of ``ratio_choices`` when given."""

    min_servers: int
    max_servers: int
    min_ratio: float
    max_ratio: float
    ratio_choices: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not 1 <= self.min_servers <= self.max_servers:
            raise ValueError("need 1 <= min_servers <= max_servers")
        if not 0 < self.min_ratio <= self.max_ratio:
            raise ValueError("need 0 < min_ratio <= max_ratio")

    def servers(self, generator: torch.Generator) -> int:
        return sampling.log_integer(generator, self.min_servers, self.max_servers)

    def users(self, num_servers: int, generator: torch.Generator) -> int:
        if self.ratio_choices:
            ratio = self.ratio_choices[sampling.integer(generator, 0, len(self.ratio_choices) - 1)]
        else:
            ratio = sampling.scalar(generator, self.min_ratio, self.max_ratio)
        return max(1, round(ratio * num_servers))

    def spread(self, count: int) -> list[int]:
        """``count`` server counts spaced geometrically from min_servers to max_servers."""
        if count == 1:
            return [self.min_servers]
        low, high = math.log(self.min_servers), math.log(self.max_servers)
        return [round(math.exp(low + k * (high - low) / (count - 1))) for k in range(count)]


def fold_into_square(points: torch.Tensor, side_m: float) -> torch.Tensor:
    """[K, 2] → [K, 2]: points reflected at the walls into [0, side]^2 (keeps a cluster's shape
    near a wall instead of piling points onto it)."""
    folded = torch.remainder(points, 2 * side_m)
    return torch.where(folded > side_m, 2 * side_m - folded, folded)


@dataclass(frozen=True)
class UniformLayout:
    """Users and servers i.i.d. uniform over the square."""

    def place(
        self, num_users: int, num_servers: int, side_m: float, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions (m): users [N, 2], servers [M, 2]."""
        return (
            sampling.uniform(generator, 0.0, side_m, (num_users, 2)),
            sampling.uniform(generator, 0.0, side_m, (num_servers, 2)),
        )


@dataclass(frozen=True)
class HotspotLayout:
    """Users in Gaussian clusters: K hotspot centres uniform over the square, each with its own
    standard deviation (a fraction ``spread`` of the side, log-uniform); a fraction
    ``clustered`` of the users picks a centre uniformly, the rest are uniform. With
    ``server_cluster_probability`` the servers cluster around the same centres (twice the
    users' deviation), otherwise they are uniform."""

    hotspots: tuple[int, int] = (1, 6)
    spread: tuple[float, float] = (0.01, 0.08)
    clustered: tuple[float, float] = (0.7, 1.0)
    server_cluster_probability: float = 0.5

    def place(
        self, num_users: int, num_servers: int, side_m: float, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions (m): users [N, 2], servers [M, 2]."""
        count = sampling.integer(generator, *self.hotspots)
        centres = sampling.uniform(generator, 0.0, side_m, (count, 2))
        deviation = side_m * sampling.log_uniform(generator, *self.spread, (count,))
        share = sampling.scalar(generator, *self.clustered)
        users = self._around(centres, deviation, num_users, generator)
        scattered = torch.rand(num_users, generator=generator, dtype=torch.float64) >= share
        users[scattered] = sampling.uniform(generator, 0.0, side_m, (int(scattered.sum()), 2))
        if sampling.chance(generator, self.server_cluster_probability):
            servers = self._around(centres, 2 * deviation, num_servers, generator)
        else:
            servers = sampling.uniform(generator, 0.0, side_m, (num_servers, 2))
        return fold_into_square(users, side_m), fold_into_square(servers, side_m)

    @staticmethod
    def _around(centres: torch.Tensor, deviation: torch.Tensor, count: int, generator: torch.Generator) -> torch.Tensor:
        which = torch.randint(0, centres.shape[0], (count,), generator=generator)
        offset = torch.randn((count, 2), generator=generator, dtype=torch.float64)
        return centres[which] + deviation[which, None] * offset


Layout = UniformLayout | HotspotLayout


@dataclass(frozen=True)
class NeighbourLinks:
    """Which servers each user lists. Per cell, with ``radius_probability``: the servers within a
    coverage radius r = U(radius_spacings) x s (s the mean server spacing), at most the
    ``max_links`` nearest; otherwise its k nearest with k uniform in ``nearest``. A user always
    lists its best (highest-gain) server among its ``candidates`` nearest: if the rule left it
    out it replaces the farthest listed one, so no user lists more than ``max_links``. Gains
    are only computed for the candidates, which keeps a large cell's cost near N x candidates."""

    radius_probability: float = 0.5
    radius_spacings: tuple[float, float] = (0.75, 2.5)
    nearest: tuple[int, int] = (1, 8)
    max_links: int = 16
    candidates: int = 64

    def __post_init__(self) -> None:
        if not 1 <= self.nearest[0] <= self.nearest[1] <= self.max_links <= self.candidates:
            raise ValueError("need 1 <= nearest[0] <= nearest[1] <= max_links <= candidates")

    def select(
        self, distance_m: torch.Tensor, gain: torch.Tensor, spacing_m: float, generator: torch.Generator
    ) -> torch.Tensor:
        """Each user's candidates, nearest first: distances and gains [N, C] → [N, C] bool, the
        listed links."""
        num_users, count = distance_m.shape
        if sampling.chance(generator, self.radius_probability):
            limit = min(self.max_links, count)
            radius = sampling.scalar(generator, *self.radius_spacings) * spacing_m
        else:
            limit = min(sampling.integer(generator, *self.nearest), count)
            radius = math.inf
        keep = (torch.arange(count) < limit) & (distance_m <= radius)
        rows = torch.arange(num_users)
        best = gain.argmax(dim=1)
        evict = ~keep[rows, best] & (keep.sum(dim=1) >= limit)
        keep[evict, limit - 1] = False
        keep[rows, best] = True
        return keep


@dataclass(frozen=True)
class ComputeRanges:
    """Task sizes (bits), server CPUs (cycles/s), cycles per bit and device CPUs (cycles/s) of the
    spatial families. Each cell draws a typical task T and CPU F log-uniformly, then every user
    d_i = T x logU(1/task_spread, task_spread) and every server f_j = F x logU(1/cpu_spread,
    cpu_spread), so cells differ in scale and the values stay inside their ranges."""

    task_bits: tuple[float, float] = (1e4, 1e7)
    server_cpu_hz: tuple[float, float] = (1e9, 5e10)
    cycles_per_bit: tuple[float, float] = (100.0, 2000.0)
    local_cpu_hz: tuple[float, float] = (3e8, 3e9)
    task_spread: float = 3.0
    cpu_spread: float = 2.0


def around_typical(low: float, high: float, spread: float, count: int, generator: torch.Generator) -> torch.Tensor:
    """[count] values: a typical value logU(low spread, high / spread) times logU(1/spread, spread)
    each, so all lie within [low, high] (needs spread^2 <= high / low)."""
    typical = sampling.scalar(generator, low * spread, high / spread, log=True)
    return typical * sampling.log_uniform(generator, 1 / spread, spread, (count,))


def decades_below(top: float, decades: tuple[float, float], count: int, generator: torch.Generator) -> torch.Tensor:
    """[count] CPUs top x 10^(-D u_j): D ~ U(decades) per cell, u_j ~ U(0, 1) with one server
    pinned at u = 0 and one at u = 1, so any cell of two or more servers spans exactly D decades."""
    span = sampling.scalar(generator, *decades)
    position = torch.rand(count, generator=generator, dtype=torch.float64)
    pinned = torch.randperm(count, generator=generator)[:2]
    position[pinned] = torch.tensor([0.0, 1.0], dtype=torch.float64)[: pinned.shape[0]]
    return top * torch.pow(10.0, -span * position)


@dataclass(frozen=True)
class PaperCell:
    """The paper's draw: d_i, f_j, h_ij ~ U(0, 1) (clamped to >= 1e-6), every pair linked, with
    b = 1, sigma2 = 1e-9, c = 1, p_max = 1. With ``cpu_decades`` the CPUs are
    10^(-D u_j) instead (see :func:`decades_below`); with ``cpu_log_range`` each is drawn
    log-uniformly from that range. Device CPUs are U(0, local_cpu_max]."""

    cpu_decades: tuple[float, float] | None = None
    cpu_log_range: tuple[float, float] | None = None
    local_cpu_max: float = 0.3

    def __post_init__(self) -> None:
        if self.cpu_decades is not None and self.cpu_log_range is not None:
            raise ValueError("give cpu_decades or cpu_log_range, not both")

    def __call__(self, num_users: int, num_servers: int, generator: torch.Generator) -> Scenario:
        task = sampling.positive_unit(generator, (num_users,))
        cpu = self._cpu(num_servers, generator)
        gain = sampling.positive_unit(generator, (num_users, num_servers))
        return Scenario.from_dense(task, cpu, gain, Params())

    def _cpu(self, count: int, generator: torch.Generator) -> torch.Tensor:
        if self.cpu_decades is not None:
            return decades_below(1.0, self.cpu_decades, count, generator)
        if self.cpu_log_range is not None:
            return sampling.log_uniform(generator, *self.cpu_log_range, (count,))
        return sampling.positive_unit(generator, (count,))

    def local_cpu(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """[count] device CPUs in (0, local_cpu_max]."""
        return self.local_cpu_max * (1 - torch.rand(count, generator=generator, dtype=torch.float64))


@dataclass(frozen=True)
class SpatialCell:
    """Users and servers placed by ``layout`` in a square of side s sqrt(M), s the mean server
    spacing, log-uniform in ``site_spacing_m`` (so server density, not M, sets the regime).
    One :class:`Radio` drawn per cell gives gains, noise, bandwidth and p_max. Every pair is
    linked, unless ``links`` is set: then with ``sparse_probability`` each user lists only
    its neighbours. Tasks and CPUs come from ``compute``; with ``cpu_decades`` the CPUs
    are F_top x 10^(-D u_j), F_top log-uniform in the top factor 5 of ``server_cpu_hz``."""

    layout: Layout = field(default_factory=UniformLayout)
    links: NeighbourLinks | None = None
    sparse_probability: float = 1.0
    site_spacing_m: tuple[float, float] = (30.0, 3000.0)
    radio: RadioRanges = field(default_factory=RadioRanges)
    compute: ComputeRanges = field(default_factory=ComputeRanges)
    cpu_decades: tuple[float, float] | None = None

    def __call__(self, num_users: int, num_servers: int, generator: torch.Generator) -> Scenario:
        spacing = sampling.scalar(generator, *self.site_spacing_m, log=True)
        users_xy, servers_xy = self.layout.place(num_users, num_servers, spacing * math.sqrt(num_servers), generator)
        radio = Radio.draw(self.radio, generator)
        horizontal = torch.cdist(users_xy, servers_xy, compute_mode="donot_use_mm_for_euclid_dist")
        if self.links is not None and sampling.chance(generator, self.sparse_probability):
            user, server, gain = self._neighbour_links(self.links, horizontal, radio, spacing, generator)
        else:
            gain = radio.gain(horizontal, generator).reshape(-1)
            user = torch.arange(num_users).repeat_interleave(num_servers)
            server = torch.arange(num_servers).repeat(num_users)
        task, cpu, cycles = self._computing(num_users, num_servers, generator)
        params = Params(
            bandwidth=radio.bandwidth_hz, noise_power=radio.noise_w, cycles_per_bit=cycles, p_max=radio.p_max_w
        )
        return Scenario.from_links(task, cpu, user, server, gain, params)

    @staticmethod
    def _neighbour_links(
        links: NeighbourLinks, horizontal_m: torch.Tensor, radio: Radio, spacing_m: float, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """[N, M] distances → the listed links' users, servers and gains [E]."""
        num_users, num_servers = horizontal_m.shape
        count = min(links.candidates, num_servers)
        distance, server = torch.topk(horizontal_m, count, dim=1, largest=False, sorted=True)
        gain = radio.gain(distance, generator)
        keep = links.select(distance, gain, spacing_m, generator)
        user = torch.arange(num_users)[:, None].expand(num_users, count)
        return user[keep], server[keep], gain[keep]

    def local_cpu(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """[count] device CPUs, log-uniform in ``compute.local_cpu_hz``."""
        return sampling.log_uniform(generator, *self.compute.local_cpu_hz, (count,))

    def _computing(
        self, num_users: int, num_servers: int, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, float]:
        compute = self.compute
        task = around_typical(*compute.task_bits, compute.task_spread, num_users, generator)
        if self.cpu_decades is None:
            cpu = around_typical(*compute.server_cpu_hz, compute.cpu_spread, num_servers, generator)
        else:
            high = compute.server_cpu_hz[1]
            top = sampling.scalar(generator, high / 5, high, log=True)
            cpu = decades_below(top, self.cpu_decades, num_servers, generator)
        return task, cpu, sampling.scalar(generator, *compute.cycles_per_bit, log=True)


def power_law_gain(
    distance: torch.Tensor, exponent: float, shadowing_db: float, mean_gain: float, generator: torch.Generator
) -> torch.Tensor:
    """[...] distances (any unit, > 0) → [...] gains d^-exponent x 10^(X / 10), X ~ N(0,
    shadowing_db^2) dB per link, rescaled so their mean is ``mean_gain``: the rescaling
    cancels the distance unit, so only the cell's geometry and shadowing shape the gains."""
    shadowing = shadowing_db * torch.randn(distance.shape, generator=generator, dtype=torch.float64)
    gain = torch.pow(distance, -exponent) * torch.pow(10.0, shadowing / 10)
    return gain * (mean_gain / gain.mean())


@dataclass(frozen=True)
class GeometricCell:
    """The paper's units (b = c = p_max = 1, sigma2 = 1e-9; d_i, f_j ~ U(0, 1)) with geometric
    gains: users and servers uniform in a square of side sqrt(M) (one unit of server spacing),
    h_ij = d_ij^-exponent with log-normal shadowing of U(shadowing_db) dB, normalised to a mean
    gain of ``mean_gain`` (:func:`power_law_gain`). Distances are clamped to ``min_distance``
    spacings so one user on top of a server cannot dwarf every other link."""

    exponent: float = 3.0
    shadowing_db: tuple[float, float] = (4.0, 10.0)
    mean_gain: float = 0.5
    min_distance: float = 0.1
    local_cpu_max: float = 0.3

    def __call__(self, num_users: int, num_servers: int, generator: torch.Generator) -> Scenario:
        task = sampling.positive_unit(generator, (num_users,))
        cpu = sampling.positive_unit(generator, (num_servers,))
        side = math.sqrt(num_servers)
        users_xy, servers_xy = UniformLayout().place(num_users, num_servers, side, generator)
        distance = torch.cdist(users_xy, servers_xy, compute_mode="donot_use_mm_for_euclid_dist")
        shadowing = sampling.scalar(generator, *self.shadowing_db)
        gain = power_law_gain(
            distance.clamp(min=self.min_distance), self.exponent, shadowing, self.mean_gain, generator
        )
        return Scenario.from_dense(task, cpu, gain, Params())

    def local_cpu(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """[count] device CPUs in (0, local_cpu_max]."""
        return self.local_cpu_max * (1 - torch.rand(count, generator=generator, dtype=torch.float64))


CellModel = PaperCell | SpatialCell | GeometricCell


@dataclass(frozen=True)
class Family:
    """A seeded cell generator: a size range, cell models (one picked uniformly per cell) and the
    local-CPU rule. ``local_fraction`` None: with ``local_probability`` a cell gives a fraction
    U(0, 1) of its devices a local CPU, otherwise none; a number fixes the fraction (0: never).
    The devices are chosen at random, ceil(fraction N) of them."""

    sizes: Sizes
    cells: tuple[CellModel, ...]
    local_fraction: float | None = None
    local_probability: float = 0.5

    def __post_init__(self) -> None:
        if not self.cells:
            raise ValueError("a family needs at least one cell model")
        if self.local_fraction is not None and not 0 <= self.local_fraction <= 1:
            raise ValueError("local_fraction must lie in [0, 1]")

    def size(self, generator: torch.Generator) -> tuple[int, int]:
        """(num_users, num_servers) drawn from :attr:`sizes`."""
        servers = self.sizes.servers(generator)
        return self.sizes.users(servers, generator), servers

    def __call__(
        self, generator: torch.Generator, *, num_servers: int | None = None, num_users: int | None = None
    ) -> Scenario:
        """One cell; M drawn unless given, N drawn from M's ratio unless given."""
        servers = self.sizes.servers(generator) if num_servers is None else num_servers
        users = self.sizes.users(servers, generator) if num_users is None else num_users
        cell = self.cells[sampling.integer(generator, 0, len(self.cells) - 1)]
        scenario = cell(users, servers, generator)
        local = self._local_cpu(cell, users, generator)
        if not bool((local > 0).any()):
            return scenario
        with_local = dataclasses.replace(scenario, local_cpu=local)
        with_local.check()
        return with_local

    def with_local_fraction(self, fraction: float | None) -> Family:
        return dataclasses.replace(self, local_fraction=fraction)

    def _local_cpu(self, cell: CellModel, num_users: int, generator: torch.Generator) -> torch.Tensor:
        fraction = self.local_fraction
        if fraction is None:
            fraction = (
                sampling.scalar(generator, 0.0, 1.0) if sampling.chance(generator, self.local_probability) else 0.0
            )
        count = math.ceil(fraction * num_users)
        local = torch.zeros(num_users, dtype=torch.float64)
        if count:
            chosen = torch.randperm(num_users, generator=generator)[:count]
            local[chosen] = cell.local_cpu(count, generator)
        return local


SPARSE_LINKS = NeighbourLinks()
# 8 to 16 links per user: radius 1.6 to 2.26 spacings holds pi r^2 = 8 to 16 servers on average.
LARGE_SPARSE_LINKS = NeighbourLinks(radius_spacings=(1.6, 2.26), nearest=(8, 16), max_links=16)

FAMILIES: Mapping[str, Family] = MappingProxyType(
    {
        "paper": Family(Sizes(1, 50, 2.0, 3.0, ratio_choices=(2.0, 3.0)), (PaperCell(),)),
        "pathloss": Family(Sizes(1, 40, 0.5, 6.0), (SpatialCell(),)),
        "sparse": Family(Sizes(2, 100, 1.0, 6.0), (SpatialCell(links=SPARSE_LINKS),)),
        "hotspots": Family(
            Sizes(1, 40, 2.0, 8.0), (SpatialCell(layout=HotspotLayout(), links=SPARSE_LINKS, sparse_probability=0.5),)
        ),
        "hetero_cpu": Family(
            Sizes(2, 40, 1.5, 4.0),
            (
                PaperCell(cpu_decades=(2.0, 3.0)),
                SpatialCell(links=SPARSE_LINKS, sparse_probability=0.5, cpu_decades=(2.0, 3.0)),
            ),
        ),
        "overload": Family(
            Sizes(1, 30, 4.0, 12.0), (PaperCell(), SpatialCell(links=SPARSE_LINKS, sparse_probability=0.5))
        ),
        "large_sparse": Family(Sizes(100, 300, 3.0, 5.0), (SpatialCell(links=LARGE_SPARSE_LINKS),)),
        "cpu_decades": Family(Sizes(15, 15, 3.0, 3.0), (PaperCell(cpu_log_range=(0.01, 10.0)),)),
        "pathloss_alpha": Family(Sizes(2, 40, 2.0, 3.0, ratio_choices=(2.0, 3.0)), (GeometricCell(),)),
        "paper_large": Family(Sizes(60, 100, 2.0, 3.0, ratio_choices=(2.0, 3.0)), (PaperCell(),)),
    }
)

DEFAULT_WEIGHTS: Mapping[str, float] = MappingProxyType(
    {
        "paper": 2.0,
        "pathloss": 2.0,
        "sparse": 1.5,
        "hotspots": 1.5,
        "hetero_cpu": 1.0,
        "overload": 1.0,
        "large_sparse": 1.0,
        "cpu_decades": 1.0,
        "pathloss_alpha": 1.0,
        # Two cells of M = 60-100 already exceed a group's 10^4 links: half weight keeps its cost.
        "paper_large": 0.5,
    }
)


@dataclass(frozen=True)
class Mixture:
    """A training sampler: each call picks a family by ``weights`` and a size from its range, and
    returns a group of cells of that family and size: cells are drawn until they hold
    ``target_links`` links in all, with at least ``min_cells`` and at most ``max_cells``. One
    size per group gives every size about the same cost per step; the cells differ in
    everything else."""

    weights: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_WEIGHTS))
    families: Mapping[str, Family] = field(default_factory=lambda: dict(FAMILIES))
    target_links: int = 10_000
    min_cells: int = 2
    max_cells: int = 64

    def __post_init__(self) -> None:
        unknown = set(self.weights) - set(self.families)
        if unknown:
            raise ValueError(f"weights name unknown families: {sorted(unknown)}")
        if any(w < 0 for w in self.weights.values()) or not sum(self.weights.values()) > 0:
            raise ValueError("weights must be >= 0 with a positive sum")
        if not 1 <= self.min_cells <= self.max_cells:
            raise ValueError("need 1 <= min_cells <= max_cells")

    def pick(self, generator: torch.Generator) -> str:
        """A family name, drawn by weight."""
        names = list(self.weights)
        weights = torch.tensor([self.weights[name] for name in names], dtype=torch.float64)
        return names[int(torch.multinomial(weights, 1, generator=generator))]

    def group(self, generator: torch.Generator) -> tuple[str, list[Scenario]]:
        """(family name, cells of one size)."""
        name = self.pick(generator)
        family = self.families[name]
        users, servers = family.size(generator)
        cells: list[Scenario] = []
        links = 0
        while len(cells) < self.max_cells and (len(cells) < self.min_cells or links < self.target_links):
            cells.append(family(generator, num_servers=servers, num_users=users))
            links += cells[-1].num_links
        return name, cells

    def __call__(self, generator: torch.Generator) -> list[Scenario]:
        return self.group(generator)[1]


def reference_set(family: str | Family, count: int = REFERENCE_COUNT, seed: int = REFERENCE_SEED) -> list[Scenario]:
    """A fixed set of ``count`` cells of ``family`` (a :data:`FAMILIES` name or a family), with M
    spaced geometrically over its range (:meth:`Sizes.spread`) and everything else drawn from
    ``seed``: the same arguments always give the same cells."""
    generator = torch.Generator().manual_seed(seed)
    chosen = FAMILIES[family] if isinstance(family, str) else family
    return [chosen(generator, num_servers=servers) for servers in chosen.sizes.spread(count)]
