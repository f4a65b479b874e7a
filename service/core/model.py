"""The link-output graph neural network (LOGNN) of the paper, eqs. (5)-(9), in plain torch.

The bipartite user-server graph is held as padded dense tensors with masks: user states
[B, N, H], server states [B, M, H] and link states [B, N, M, H]. At the sizes the service
accepts, dense batched matmuls and masked softmaxes beat index/scatter message passing
on CPU (no gather/scatter kernels, one fused op per step), and absent links are handled
by the mask, so sparse scenarios need no second code path.

This file holds only modules and their config: no I/O, no settings, no post-processing.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import NamedTuple

import torch
from torch import nn


@dataclass(frozen=True)
class LOGNNConfig:
    """Everything needed to rebuild a :class:`LOGNN`; checkpoints store it as a dict.

    ``edge_features``: ``"gain"`` is the paper's single edge feature h_ij; ``"gain+snr"``
    adds log10(1 + h/sigma2) / 10, which keeps the huge SNR range of real gains readable.
    ``head_uses_link``: the paper's heads see only the two node states; ours also see the
    link's own features, so two servers with equal states but different gains differ.
    """

    hidden: int = 64
    layers: int = 2
    negative_slope: float = 0.2
    edge_features: str = "gain+snr"
    head_uses_link: bool = True

    @property
    def edge_dim(self) -> int:
        return {"gain": 1, "gain+snr": 2}[self.edge_features]

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> LOGNNConfig:
        known = {name: values[name] for name in cls.__dataclass_fields__ if name in values}
        return cls(**known)


class LinkOutputs(NamedTuple):
    """Raw per-link scores, each [B, N, M]: offload and power logits over each user's
    links, and CPU logits over each server's links (softmaxes are applied downstream)."""

    offload: torch.Tensor
    power: torch.Tensor
    cpu: torch.Tensor


def masked_softmax(scores: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Softmax over ``dim`` restricted to ``mask``; rows with no true entry give all zeros."""
    scores = scores.masked_fill(~mask, -math.inf)
    peak = scores.amax(dim=dim, keepdim=True).clamp(min=-1e30)
    weights = torch.exp(scores - peak) * mask
    return weights / weights.sum(dim=dim, keepdim=True).clamp(min=1e-30)


class BipartiteAttention(nn.Module):
    """One GAT-style update of one side of the bipartite graph from the other side.

    Shapes: ``target`` [B, T, H], ``source`` [B, S, H], ``link`` [B, T, S, H],
    ``mask`` [B, T, S] → [B, T, H]. Message m_ts = W_m [s_s, e_ts]; attention
    α_ts = softmax_s LeakyReLU(a_t·s_t + a_s·s_s + a_e·e_ts) (eq. 7); the new state is
    φ([s_t, Σ_s α_ts m_ts]) (eq. 6), with a residual connection.
    """

    def __init__(self, hidden: int, negative_slope: float) -> None:
        super().__init__()
        self.message_source = nn.Linear(hidden, hidden)
        self.message_link = nn.Linear(hidden, hidden, bias=False)
        self.attend_target = nn.Linear(hidden, 1)
        self.attend_source = nn.Linear(hidden, 1, bias=False)
        self.attend_link = nn.Linear(hidden, 1, bias=False)
        self.update = nn.Sequential(
            nn.Linear(2 * hidden, hidden), nn.LeakyReLU(negative_slope), nn.Linear(hidden, hidden)
        )
        self.activation = nn.LeakyReLU(negative_slope)
        self.norm = nn.LayerNorm(hidden)

    def forward(
        self, target: torch.Tensor, source: torch.Tensor, link: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        message = self.activation(self.message_source(source).unsqueeze(-3) + self.message_link(link))
        score = (
            self.attend_target(target)
            + self.attend_source(source).transpose(-1, -2)
            + self.attend_link(link).squeeze(-1)
        )
        weight = masked_softmax(self.activation(score), mask, dim=-1)
        pooled = torch.einsum("bts,btsh->bth", weight, message)
        return self.norm(target + self.update(torch.cat([target, pooled], dim=-1)))


class LinkHead(nn.Module):
    """Link-output head: [B, A, H] and [B, Z, H] node states (and [B, A, Z, H] link
    states) → [B, A, Z, outputs] scores, i.e. W[s_a, s_z] of eqs. (8)-(9) as a 2-layer MLP."""

    def __init__(self, hidden: int, outputs: int, negative_slope: float, uses_link: bool) -> None:
        super().__init__()
        self.first = nn.Linear(hidden, hidden)
        self.second = nn.Linear(hidden, hidden, bias=False)
        self.link = nn.Linear(hidden, hidden, bias=False) if uses_link else None
        self.out = nn.Sequential(nn.LeakyReLU(negative_slope), nn.Linear(hidden, outputs))

    def forward(self, first: torch.Tensor, second: torch.Tensor, link: torch.Tensor) -> torch.Tensor:
        joint = self.first(first).unsqueeze(-2) + self.second(second).unsqueeze(-3)
        if self.link is not None:
            joint = joint + self.link(link)
        return self.out(joint)


class LOGNN(nn.Module):
    """The full network: embeddings, ``layers`` rounds of user↔server attention, link heads.

    ``forward`` takes canonical-unit tensors: ``task_size`` [B, N], ``cpu`` [B, M],
    ``gain`` [B, N, M], ``noise_power`` [B] and ``link_mask`` [B, N, M] (bool), and
    returns :class:`LinkOutputs`.
    """

    def __init__(self, config: LOGNNConfig = LOGNNConfig()) -> None:
        super().__init__()
        self.config = config
        hidden, slope = config.hidden, config.negative_slope
        self.embed_user = nn.Linear(1, hidden)
        self.embed_server = nn.Linear(1, hidden)
        self.embed_link = nn.Sequential(
            nn.Linear(config.edge_dim, hidden), nn.LeakyReLU(slope), nn.Linear(hidden, hidden)
        )
        self.user_layers = nn.ModuleList(BipartiteAttention(hidden, slope) for _ in range(config.layers))
        self.server_layers = nn.ModuleList(BipartiteAttention(hidden, slope) for _ in range(config.layers))
        self.user_head = LinkHead(hidden, 2, slope, config.head_uses_link)
        self.server_head = LinkHead(hidden, 1, slope, config.head_uses_link)

    @classmethod
    def from_checkpoint(cls, config: dict, state_dict: dict) -> LOGNN:
        """Rebuild a model from a checkpoint's own config and load its weights strictly."""
        model = cls(LOGNNConfig.from_dict(config))
        model.load_state_dict(state_dict)
        return model

    def edge_features(self, gain: torch.Tensor, noise_power: torch.Tensor) -> torch.Tensor:
        """[B, N, M] gains → [B, N, M, edge_dim] link input features."""
        features = [gain]
        if self.config.edge_features == "gain+snr":
            snr = gain / noise_power.reshape(-1, 1, 1)
            features.append(torch.log10(1.0 + snr) / 10.0)
        return torch.stack(features, dim=-1)

    def forward(
        self,
        task_size: torch.Tensor,
        cpu: torch.Tensor,
        gain: torch.Tensor,
        noise_power: torch.Tensor,
        link_mask: torch.Tensor,
    ) -> LinkOutputs:
        user = self.embed_user(task_size.unsqueeze(-1))
        server = self.embed_server(cpu.unsqueeze(-1))
        link = self.embed_link(self.edge_features(gain, noise_power))
        link_t = link.transpose(1, 2)
        mask_t = link_mask.transpose(1, 2)
        for user_layer, server_layer in zip(self.user_layers, self.server_layers):
            user, server = (user_layer(user, server, link, link_mask), server_layer(server, user, link_t, mask_t))
        user_scores = self.user_head(user, server, link)
        cpu_scores = self.server_head(server, user, link_t).squeeze(-1).transpose(1, 2)
        return LinkOutputs(user_scores[..., 0], user_scores[..., 1], cpu_scores)
