"""``lognn``: one LOGNN forward pass, the default exact post-processing pipeline, and the
safety floor (:func:`service.core.postprocess.decide`)."""

from __future__ import annotations

from service.core.postprocess import Scorer, decide

from .base import SolverAnswer, SolveRequest, SolverSpec, require_model


def _solve(request: SolveRequest, model: Scorer | None = None) -> SolverAnswer:
    batch = request.scenario.as_batch()
    decision = decide(require_model(model, "lognn"), batch)
    return SolverAnswer(decision.allocation.scenario(batch, 0), decision.source[0])


SPEC = SolverSpec(
    "lognn",
    _solve,
    needs_model=True,
    normalises=True,
    description="one LOGNN forward pass, exact post-processing, never worse than a best-SNR floor",
)
