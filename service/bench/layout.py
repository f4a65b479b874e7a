"""Dense padded tensors against an edge-list (index/scatter) layout, for one attention layer.

docs/MODEL.md argues for the dense layout with these figures; ``lognn bench quality
--layout`` prints them. The edge-list variant computes exactly the same layer as
:class:`service.core.model.BipartiteAttention` (it is checked against it before timing), with
``index_add_`` and ``scatter_reduce`` over the present links only.
"""

from __future__ import annotations

import statistics
import time
from functools import partial

import torch

from service.core.model import BipartiteAttention


def edge_list_attention(
    layer: BipartiteAttention, target: torch.Tensor, source: torch.Tensor, link: torch.Tensor, edges: torch.Tensor
) -> torch.Tensor:
    """The same update as ``layer`` for one scenario: ``target`` [T, H], ``source`` [S, H],
    ``link`` [E, H] (the present links' states) and ``edges`` [2, E] (target, source)."""
    to, source_index = edges
    message = layer.activation(layer.message_source(source)[source_index] + layer.message_link(link))
    score = layer.activation(
        layer.attend_target(target)[to, 0]
        + layer.attend_source(source)[source_index, 0]
        + layer.attend_link(link)[:, 0]
    )
    peak = torch.full((target.shape[0],), -torch.inf).scatter_reduce(0, to, score, "amax")
    weight = torch.exp(score - peak[to])
    total = torch.zeros(target.shape[0]).index_add_(0, to, weight)
    pooled = torch.zeros_like(target).index_add_(0, to, message * (weight / total[to]).unsqueeze(-1))
    return layer.norm(target + layer.update(torch.cat([target, pooled], dim=-1)))


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        started = time.process_time()
        fn()
        times.append(time.process_time() - started)
    return 1e3 * statistics.median(times)


def layout_rows(
    cases=((90, 30, 1.0), (500, 100, 1.0), (500, 100, 0.05)), hidden: int = 64, repeats: int = 20
) -> list[dict]:
    """Median CPU ms of one user-side layer per layout, single-threaded, per (N, M, link density)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    layer = BipartiteAttention(hidden, 0.2).eval()
    rows = []
    try:
        with torch.no_grad():
            for users, servers, density in cases:
                generator = torch.Generator().manual_seed(users + servers)
                mask = torch.rand(users, servers, generator=generator) < density
                mask[torch.arange(users), torch.randint(servers, (users,), generator=generator)] = True
                target, source = torch.randn(users, hidden), torch.randn(servers, hidden)
                dense_link = torch.randn(users, servers, hidden) * mask.unsqueeze(-1)
                edges = torch.nonzero(mask).t()
                sparse_link = dense_link[edges[0], edges[1]]
                dense = layer(target[None], source[None], dense_link[None], mask[None])[0]
                sparse = edge_list_attention(layer, target, source, sparse_link, edges)
                if not torch.allclose(dense, sparse, atol=1e-4):
                    raise AssertionError("the edge-list layer disagrees with the dense one")
                rows.append(
                    {
                        "users": users,
                        "servers": servers,
                        "links": int(mask.sum()),
                        "dense_ms": _median_ms(
                            partial(layer, target[None], source[None], dense_link[None], mask[None]), repeats
                        ),
                        "edge_list_ms": _median_ms(
                            partial(edge_list_attention, layer, target, source, sparse_link, edges), repeats
                        ),
                    }
                )
    finally:
        torch.set_num_threads(previous)
    return rows


def layout_markdown(rows: list[dict]) -> str:
    lines = [
        "### One attention layer: dense padded vs edge list (median CPU ms, 1 thread)",
        "",
        "| N | M | links | dense | edge list | edge list / dense |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['users']} | {row['servers']} | {row['links']} | {row['dense_ms']:.3f} | "
            f"{row['edge_list_ms']:.3f} | {row['edge_list_ms'] / row['dense_ms']:.2f} |"
        )
    return "\n".join(lines) + "\n"
