"""The paper's MLP baselines, MLP(TR) and MLP(DI): a 4-layer, 64-wide perceptron of fixed size.

Its input is the flattened canonical-unit (d, f, h) of a cell with exactly ``users`` users
and ``servers`` servers; its output is one offload, power and CPU logit per link, turned
into an allocation by the paper's softmax heads (x and p over each user's links, f over
each server's links) and :func:`service.core.problem.make_feasible`.

- MLP(TR) is trained for the exact size it is applied to (training lives in
  :mod:`service.paper.training_methods`).
- MLP(DI) is trained once, at the smallest size, and applied unchanged to bigger cells: it
  allocates the block of users and servers it can see (the first ``users`` users and
  ``servers`` servers); every other link gets random weights, as the paper describes.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass

import torch
from torch import nn

from service.core.model import LinkOutputs, masked_softmax
from service.core.problem import Allocation, Batch, denormalise, make_feasible, normalise


@dataclass(frozen=True)
class MLPConfig:
    """Size the MLP is built for, and the paper's 4 layers of width 64."""

    users: int
    servers: int
    hidden: int = 64
    layers: int = 4

    @property
    def inputs(self) -> int:
        return self.users + self.servers + self.users * self.servers

    def to_dict(self) -> dict:
        return asdict(self)


class AllocationMLP(nn.Module):
    """Fixed-size MLP: ``task_size`` [B, N], ``cpu`` [B, M], ``gain`` [B, N, M] → three
    [B, N, M] logit tensors (:class:`LinkOutputs`), with N, M the configured size."""

    def __init__(self, config: MLPConfig) -> None:
        super().__init__()
        self.config = config
        widths = [config.inputs] + [config.hidden] * (config.layers - 1)
        hidden_layers = []
        for width_in, width_out in itertools.pairwise(widths):
            hidden_layers += [nn.Linear(width_in, width_out), nn.ReLU()]
        self.body = nn.Sequential(*hidden_layers)
        self.out = nn.Linear(config.hidden, 3 * config.users * config.servers)

    def forward(self, task_size: torch.Tensor, cpu: torch.Tensor, gain: torch.Tensor) -> LinkOutputs:
        features = torch.cat([task_size, cpu, gain.flatten(1)], dim=-1)
        logits = self.out(self.body(features)).reshape(-1, 3, self.config.users, self.config.servers)
        return LinkOutputs(logits[:, 0], logits[:, 1], logits[:, 2])


def softmax_heads(canonical: Batch, scores: LinkOutputs) -> Allocation:
    """The paper's heads on [B, N, M] logits: x and p (times p_max) softmaxed over each user's
    links, f (times the server's CPU) over each server's links. Differentiable, float64."""
    mask = canonical.link_mask
    offload = masked_softmax(scores.offload.double(), mask, dim=-1)
    power = masked_softmax(scores.power.double(), mask, dim=-1) * canonical.p_max.reshape(-1, 1, 1)
    cpu = masked_softmax(scores.cpu.double(), mask, dim=-2) * canonical.cpu.unsqueeze(-2)
    return Allocation(offload, power, cpu)


def mlp_scores(model: AllocationMLP, canonical: Batch) -> LinkOutputs:
    """Logits for a canonical batch of exactly the model's size."""
    expected = (model.config.users, model.config.servers)
    if tuple(canonical.gain.shape[1:]) != expected:
        raise ValueError(
            f"this MLP takes {expected[0]} users x {expected[1]} servers, got {tuple(canonical.gain.shape[1:])}"
        )
    dtype = next(model.parameters()).dtype
    view = canonical.to(dtype)
    return model(view.task_size, view.cpu, view.gain)


def mlp_allocation(model: AllocationMLP, batch: Batch) -> Allocation:
    """MLP(TR): feasible allocation of a raw-unit batch of exactly the model's size."""
    canonical, scale = normalise(batch)
    with torch.no_grad():
        soft = softmax_heads(canonical, mlp_scores(model, canonical))
    return denormalise(make_feasible(canonical, soft.offload, soft.power, soft.cpu_share), scale)


def mlp_di_allocation(model: AllocationMLP, batch: Batch, seed: int = 0) -> Allocation:
    """MLP(DI): feasible allocation of a raw-unit batch of any size.

    The model sees the first ``users`` x ``servers`` block (zero-padded if the cell is
    smaller). In every row (x, p) and column (f), the links of that block share the fraction
    of the row or column that they make up, split as the model says; the other links share
    the rest by random weights. A user the model cannot see is therefore allocated at random.
    """
    canonical, scale = normalise(batch)
    seen_users, seen_servers = model.config.users, model.config.servers
    block = _block(canonical, seen_users, seen_servers)
    with torch.no_grad():
        soft = softmax_heads(block, mlp_scores(model, block))
    users, servers = canonical.gain.shape[1:]
    rows, cols = min(users, seen_users), min(servers, seen_servers)
    seen = torch.zeros_like(canonical.link_mask)
    seen[:, :rows, :cols] = True
    seen &= canonical.link_mask
    generator = torch.Generator().manual_seed(seed)

    def blended(model_share: torch.Tensor, dim: int) -> torch.Tensor:
        full = torch.zeros_like(canonical.gain)
        full[:, :rows, :cols] = model_share[:, :rows, :cols]
        noise = torch.rand(canonical.gain.shape, generator=generator, dtype=torch.float64)
        return _blend(full, noise, seen, canonical.link_mask, dim)

    # The heads' power and CPU are absolute; blend their proportions, then scale back.
    offload = blended(soft.offload, -1)
    power = blended(soft.power / block.p_max.reshape(-1, 1, 1), -1) * canonical.p_max.reshape(-1, 1, 1)
    cpu = blended(soft.cpu_share / block.cpu.unsqueeze(-2).clamp(min=1e-300), -2) * canonical.cpu.unsqueeze(-2)
    return denormalise(make_feasible(canonical, offload, power, cpu), scale)


def _block(canonical: Batch, users: int, servers: int) -> Batch:
    """The first ``users`` x ``servers`` of a canonical batch, cropped or zero-padded."""
    size = canonical.size

    def fit(tensor: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
        out = torch.zeros((size, *shape), dtype=tensor.dtype)
        region = tuple(slice(0, min(a, b)) for a, b in zip(shape, tensor.shape[1:]))
        out[(slice(None), *region)] = tensor[(slice(None), *region)]
        return out

    return Batch(
        fit(canonical.task_size, (users,)),
        fit(canonical.cpu, (servers,)),
        fit(canonical.gain, (users, servers)),
        fit(canonical.user_mask, (users,)),
        fit(canonical.server_mask, (servers,)),
        canonical.bandwidth,
        canonical.noise_power,
        canonical.cycles_per_bit,
        canonical.p_max,
    )


def _blend(
    model_share: torch.Tensor, noise: torch.Tensor, seen: torch.Tensor, present: torch.Tensor, dim: int
) -> torch.Tensor:
    """Proportions along ``dim`` that sum to 1 over present links: the seen links get their
    share of the count, split by ``model_share`` (which sums to 1 over them), the unseen
    ones the rest, split by ``noise``."""
    unseen = present & ~seen
    count = present.sum(dim, keepdim=True).clamp(min=1)
    seen_count = seen.sum(dim, keepdim=True)
    unseen_count = unseen.sum(dim, keepdim=True)
    noise = noise * unseen
    random_share = noise / noise.sum(dim, keepdim=True).clamp(min=1e-300)
    model_part = model_share * seen * (seen_count / count)
    return model_part + random_share * (unseen_count / count)
