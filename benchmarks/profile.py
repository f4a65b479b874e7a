"""``lognn bench profile``: where the time of one /allocate goes, stage by stage, in process.

For each payload of ``lognn bench http`` it runs the request path's own functions one stage at
a time, on one torch thread, and prints the median milliseconds of each stage:
parse (msgspec into the structs generated from the pydantic models), scenario (the contract's checks and the tensors), the
stages of the service's own decision (normalise, forward, post-processing: association,
moves, floor, KKT CPU; denormalise), timed through its stage callback, check (feasibility
and the exact objective of the returned numbers), answer (the response body) and serialise
(orjson). HTTP itself is what ``lognn bench http``'s floor measures.
Then, per payload, the improving-move rounds of the default pipeline from the network's
association, run by the compiled kernel (:func:`service.core.problem.improve`; the vectorised
torch version it replaced is now the tests' oracle). With ``--forward`` it times the forward pass
under ``no_grad`` and ``inference_mode``; the compiled engine the service answers with
(:class:`service.core.compiled_forward.CompiledForward`, from the float64 canonical batch to
float64 scores, so its casts are in its time) and the two ways it chooses from by size,
"numba only" and "numba + torch layers" (its per-node dense layers as torch products); and, with
``--compile``, ``torch.compile(dynamic=True)`` (its compile time too). With ``--cprofile`` it also prints cProfile's top functions. The
tables' figures go to the result file (``benchmarks/results/profile.json`` by default).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, cast

import orjson
import torch

from benchmarks.cells import dense_cell, request_bytes, sparse_cell
from benchmarks.harness import add_results_option, write_results
from service.core.postprocess import DECIDE_STAGES

if TYPE_CHECKING:
    from service.core.model import LOGNN
    from service.core.postprocess import Scorer
    from service.core.problem import Scenario
    from service.serving.runtime import Service

STAGES = ("parse", "scenario", *DECIDE_STAGES, "check", "answer", "serialise")
PAYLOADS = {
    "dense 90x30": (lambda: dense_cell(90, 30), True, 200),
    "sparse 400x100, 8/user": (lambda: sparse_cell(400, 100, 8), False, 100),
    "sparse 3000x1000, 16/user": (lambda: sparse_cell(3000, 1000, 16), False, 10),
}


def one_request(raw: bytes, service: Service, model: Scorer, times: dict[str, list[float]] | None) -> None:
    """The /allocate path for ``raw`` (lognn), stage by stage; each stage's seconds go to
    ``times``. The decision is the service's own :func:`~service.core.postprocess.decide`,
    which names its stages as it ends them."""
    from service.api.allocate import parse_cell, prepare_cell
    from service.api.answers import response_body
    from service.core.evaluation import check
    from service.core.postprocess import decide
    from service.serving.solve import Solution

    clock = [time.perf_counter()]

    def lap(stage: str) -> None:
        now = time.perf_counter()
        if times is not None:
            times[stage].append(now - clock[0])
        clock[0] = now

    body = parse_cell(raw)
    lap("parse")
    parsed = prepare_cell(service, body)
    batch = parsed.scenario.as_batch()
    lap("scenario")
    decision = decide(model, batch, stage_done=lap)
    exact = decision.allocation.scenario(batch, 0)
    measurement = check(parsed.scenario, exact)
    assert measurement.report is not None and measurement.servable, measurement.problems
    lap("check")
    answer = response_body(parsed, Solution("lognn", "bench", exact, measurement.report, 0.0, decision.source[0]))
    lap("answer")
    orjson.dumps(answer)
    lap("serialise")


def moves_row(name: str, scenario: Scenario, model: Scorer, repeats: int) -> dict:
    """One payload's row: the median milliseconds of the default pipeline's move rounds."""
    from service.core import postprocess
    from service.core.problem import improve, normalise

    canonical, _ = normalise(scenario.as_batch())
    with torch.no_grad():
        scores = postprocess.link_scores(model, canonical)
    choice = postprocess.network_choice(canonical, scores)
    power = postprocess.link_power(canonical, scores)
    rounds = postprocess.rounds_for(canonical, postprocess.MOVE_ROUNDS)
    improve(canonical, choice, power, rounds)
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        improve(canonical, choice, power, rounds)
        seconds.append(time.perf_counter() - started)
    return {
        "payload": name,
        "links": scenario.num_links,
        "rounds": int(rounds.max()),
        "compiled_ms": 1e3 * statistics.median(seconds),
    }


def forward_rows(model: LOGNN, compiled: bool) -> list[dict]:
    """Median ms of the forward pass per payload under each execution mode, the modes called
    in turn on each payload (and, with ``compiled``, the seconds of torch.compile's first
    call)."""
    from service.core.compiled_forward import CompiledForward
    from service.core.problem import normalise

    never = 2**62
    engine = CompiledForward(model)
    numba_only = CompiledForward(model, torch_layers_from=never)
    torch_layers = CompiledForward(model, torch_layers_from=0)
    for each in (engine, numba_only, torch_layers):
        each.warm_up()
    # (network, execution mode, whether it takes the float64 canonical batch itself)
    modes: dict[str, tuple[Callable[..., object], type, bool]] = {
        "no_grad": (model, torch.no_grad, False),
        "inference_mode": (model, torch.inference_mode, False),
        "numba only": (numba_only.scores, torch.inference_mode, True),
        "numba + torch layers": (torch_layers.scores, torch.inference_mode, True),
        "compiled engine": (engine.scores, torch.inference_mode, True),
    }
    if compiled:
        modes["torch.compile"] = (torch.compile(model, dynamic=True), torch.inference_mode, False)
    rows = []
    for name, (make, _, repeats) in PAYLOADS.items():
        scenario = make()
        canonical64 = normalise(scenario.as_batch())[0]
        canonical = canonical64.to(torch.float32)
        row: dict = {"payload": name, "links": scenario.num_links, "ms": {}}
        seconds: dict[str, list[float]] = {label: [] for label in modes}
        # Round-robin, so a shared machine's changing load slows every mode alike: each round
        # calls each mode twice and times the second call (the first after another mode pays
        # for the memory and caches the other left); the first round is each one's first call.
        for repeat in range(repeats + 1):
            for label, (network, mode, float64) in modes.items():
                batch = canonical64 if float64 else canonical
                with mode():
                    if repeat:
                        network(batch)
                    started = time.perf_counter()
                    network(batch)
                    elapsed = time.perf_counter() - started
                if repeat:
                    seconds[label].append(elapsed)
                elif label == "torch.compile":
                    row["compile_first_call_s"] = elapsed
        row["ms"] = {label: 1e3 * statistics.median(values) for label, values in seconds.items()}
        rows.append(row)
    return rows


def stage_rows(model: Scorer, cprofile: bool) -> tuple[list[dict], dict[str, cProfile.Profile]]:
    """Per payload, the median ms of each stage of :func:`one_request` (and, with
    ``cprofile``, a profile of as many more requests)."""
    from service.infra.settings import Settings
    from service.solvers import SOLVERS

    # The parse path reads only the service's solvers and settings.
    service = cast("Service", SimpleNamespace(solvers=SOLVERS, settings=Settings()))
    rows, profiles = [], {}
    for name, (make, dense, repeats) in PAYLOADS.items():
        scenario = make()
        raw = request_bytes(scenario, dense)
        for _ in range(3):
            one_request(raw, service, model, None)
        times: dict[str, list[float]] = {stage: [] for stage in STAGES}
        for _ in range(repeats):
            one_request(raw, service, model, times)
        medians = {stage: 1e3 * statistics.median(times[stage]) for stage in STAGES}
        rows.append({"payload": name, "links": scenario.num_links, "ms": medians, "total_ms": sum(medians.values())})
        if cprofile:
            profiler = cProfile.Profile()
            for _ in range(repeats):
                profiler.runcall(one_request, raw, service, model, None)
            profiles[name] = profiler
    return rows, profiles


def markdown(figures: dict) -> str:
    lines = ["| payload | links | " + " | ".join(STAGES) + " | total |", "|---|---|" + "---|" * (len(STAGES) + 1)]
    for row in figures["stages"]:
        cells = " | ".join(f"{row['ms'][stage]:.2f}" for stage in STAGES)
        lines.append(f"| {row['payload']} | {row['links']} | {cells} | {row['total_ms']:.2f} |")
    lines += [
        "",
        "| payload | links | rounds | compiled ms |",
        "|---|---|---|---|",
    ]
    for row in figures["moves"]:
        lines.append(f"| {row['payload']} | {row['links']} | {row['rounds']} | {row['compiled_ms']:.2f} |")
    if figures.get("forward"):
        modes = list(figures["forward"][0]["ms"])
        lines += ["", "| payload | links | " + " | ".join(f"{mode} ms" for mode in modes) + " |"]
        lines.append("|---|---|" + "---|" * len(modes))
        for row in figures["forward"]:
            mode_cells = [f"{row['ms'][mode]:.2f}" for mode in modes]
            if "compile_first_call_s" in row:
                mode_cells[-1] += f" (first call {row['compile_first_call_s']:.1f} s)"
            lines.append(f"| {row['payload']} | {row['links']} | " + " | ".join(mode_cells) + " |")
    return "\n".join(lines)


def register(kinds: argparse._SubParsersAction) -> None:
    parser = kinds.add_parser("profile", help="stage-by-stage time of the /allocate path, in process")
    parser.add_argument("--model-store", type=Path, help="model store (default: the shipped one)")
    parser.add_argument("--cprofile", action="store_true", help="also print cProfile's top functions")
    parser.add_argument(
        "--forward", action="store_true", help="also time the forward pass's execution modes, the compiled engine's too"
    )
    parser.add_argument("--compile", action="store_true", help="with --forward: torch.compile too (slow to compile)")
    add_results_option(parser, "profile")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from model_store import SHIPPED_ROOT
    from service.core.model import LOGNN
    from service.infra.settings import Settings
    from service.infra.storage import open_store
    from service.serving.models import inference_engine

    torch.set_num_threads(1)
    loaded = open_store(args.model_store or SHIPPED_ROOT).active()
    if not isinstance(loaded.model, LOGNN):
        raise TypeError(f"model version {loaded.version} is not a LOGNN")
    model = loaded.model.eval()
    # The stages are the service's own: the forward pass through the engine it answers with.
    engine = inference_engine(model, Settings().inference)
    figures: dict = {"inference": type(engine).__name__}
    figures["stages"], profiles = stage_rows(engine, args.cprofile)
    figures["moves"] = [
        moves_row(name, make(), engine, max(3, repeats // 10)) for name, (make, _, repeats) in PAYLOADS.items()
    ]
    if args.forward:
        figures["forward"] = forward_rows(model, args.compile)
    print(markdown(figures))
    for name, profiler in profiles.items():
        print(f"\ncProfile, {name}:")
        pstats.Stats(profiler).sort_stats("tottime").print_stats(15)
    write_results(args, figures)
    return 0
