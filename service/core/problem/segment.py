"""Reductions of per-link values into their users or servers (segments), linear in links.

``index`` [E] names the segment (a user or a server) of each element; ``size`` is the
number of segments. Empty segments reduce to 0 (sum), ``empty`` (max) or get no weight
(softmax). All work for any trailing shape: ``values`` [E, ...] gives [size, ...].
"""

from __future__ import annotations

import torch


def segment_sum(values: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    """[E, ...] → [size, ...]: the sum of each segment's values."""
    out = values.new_zeros((size, *tuple(values.shape[1:])))
    return out.index_add_(0, index, values)


def segment_max(values: torch.Tensor, index: torch.Tensor, size: int, empty: float = float("-inf")) -> torch.Tensor:
    """[E, ...] → [size, ...]: the largest value of each segment (``empty`` where it has none)."""
    out = values.new_full((size, *tuple(values.shape[1:])), empty)
    expanded = index.reshape((-1,) + (1,) * (values.dim() - 1)).expand_as(values)
    return out.scatter_reduce_(0, expanded, values, "amax", include_self=False)


def segment_softmax(scores: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    """[E, ...] → [E, ...]: softmax of the scores within each segment."""
    peak = segment_max(scores.detach(), index, size).clamp(min=-1e30)
    weights = torch.exp(scores - peak[index])
    total = segment_sum(weights, index, size)
    return weights / total[index].clamp(min=1e-300)


def segment_argmax(values: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    """[E] → [size] int64: the element index of each segment's largest value (lowest index
    on ties), -1 for an empty segment."""
    peak = segment_max(values, index, size)
    is_peak = values == peak[index]
    positions = torch.arange(values.shape[0], device=values.device)
    candidate = torch.where(is_peak, positions, torch.full_like(positions, values.shape[0]))
    best = torch.full((size,), values.shape[0], dtype=torch.int64, device=values.device)
    best = best.scatter_reduce_(0, index, candidate, "amin", include_self=True)
    return torch.where(best == values.shape[0], torch.full_like(best, -1), best)
