"""The /allocate answer: a :class:`service.runtime.Solution` turned into the response body."""

from __future__ import annotations

import torch

from service.runtime import Solution

from .scenarios import ParsedScenario


def response_body(parsed: ParsedScenario, solution: Solution) -> dict:
    """The /allocate answer. ``predicted_delay`` is the solution's exact evaluation of the very
    floats returned: Python floats are the tensors' float64 values, and JSON round-trips them."""
    allocation = solution.allocation
    report = solution.report
    carries = (allocation.offload != 0) | (allocation.power != 0) | (allocation.cpu_share != 0)
    rows, columns = torch.nonzero(carries, as_tuple=True)
    offload, power, cpu = (
        t[rows, columns].tolist() for t in (allocation.offload, allocation.power, allocation.cpu_share)
    )
    links = [
        {"user": parsed.user_ids[i], "server": parsed.server_ids[j], "offload": x, "power": p, "cpu": f}
        for i, j, x, p, f in zip(rows.tolist(), columns.tolist(), offload, power, cpu, strict=True)
    ]
    transmission, computing = report.transmission.tolist(), report.computing.tolist()
    users = [
        {"id": uid, "delay": t + c, "transmission_delay": t, "computing_delay": c}
        for uid, t, c in zip(parsed.user_ids, transmission, computing, strict=True)
    ]
    return {
        "model_version": solution.model_version,
        "solver": solution.solver,
        "allocations": links,
        "users": users,
        "predicted_delay": {"mean": report.mean, "total": report.total, "max": report.max},
        "inference_ms": solution.inference_s * 1000.0,
    }
