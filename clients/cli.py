"""Client commands of the ``lognn`` console script: allocate, finetune, models, health, simulate.

The service's ``lognn`` (service/cli.py) registers them beside its own; :func:`main` is the
``lognn`` of the ``lognn-client`` distribution (clients/pyproject.toml), which has these alone.
Every command talks to a running service (``--url``, default ``$LOGNN_URL`` or
http://127.0.0.1:8000) with the bearer tokens from ``--token``/``--admin-token`` or
``$LOGNN_API_TOKEN``/``$LOGNN_ADMIN_TOKEN``. Exit codes: 0 done, 1 the service refused or the
job did not end succeeded/rejected, 2 bad local input.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clients.defaults import DEFAULT_BASE_URL
from clients.errors import ApiError, InvalidRequest, LognnError
from clients.help import HelpfulParser, VersionAction, skip_httpx_cli

if TYPE_CHECKING:
    from clients.client import LognnClient
    from clients.models import (
        AllocateRequest,
        AllocateResponse,
        BatchRequest,
        BatchResponse,
        FinetuneRequest,
        Job,
        ModelList,
    )

Handler = Callable[[argparse.Namespace], int]
DISTRIBUTION = "lognn-client"


def make_client(args: argparse.Namespace) -> LognnClient:
    """The client every command uses (tests replace this to inject a transport). httpx and
    the models are imported here, when a command runs, not when the parser is built."""
    from clients.client import LognnClient

    return LognnClient(
        base_url=args.url, token=args.token, admin_token=args.admin_token, timeout=args.timeout, retries=args.retries
    )


def _connection_options() -> argparse.ArgumentParser:
    parent = argparse.ArgumentParser(add_help=False)
    group = parent.add_argument_group("connection")
    group.add_argument("--url", default=os.environ.get("LOGNN_URL", DEFAULT_BASE_URL), help="service base URL")
    group.add_argument("--token", default=os.environ.get("LOGNN_API_TOKEN"), help="bearer token for /allocate")
    group.add_argument(
        "--admin-token",
        default=os.environ.get("LOGNN_ADMIN_TOKEN"),
        help="bearer token for /finetune and activation (default: --token)",
    )
    group.add_argument("--timeout", type=float, default=30.0, help="seconds per HTTP request")
    group.add_argument("--retries", type=int, default=3, help="retries on a refused connection or a 429/503")
    return parent


def _guarded(handler: Callable[[argparse.Namespace, LognnClient], int]) -> Handler:
    """Open a client, run the command, and turn client errors into a message and exit code 1."""

    def run(args: argparse.Namespace) -> int:
        try:
            with make_client(args) as client:
                return handler(args, client)
        except ApiError as error:
            print(f"error: {error}", file=sys.stderr)
            _print_details(error)
            return 1
        except LognnError as error:
            print(f"error: {error}", file=sys.stderr)
            return 1
        except ImportError as error:  # numpy or matplotlib: lognn-client installed without its extra
            print(f"error: {error}; pip install 'lognn-client[simulate]'", file=sys.stderr)
            return 2

    return run


def _print_details(error: ApiError) -> None:
    for detail in error.details:
        print(f"  {json.dumps(detail) if not isinstance(detail, str) else detail}", file=sys.stderr)


def _positive_int(upper: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        value = int(text)
        if not 1 <= value <= upper:
            raise argparse.ArgumentTypeError(f"must be within 1..{upper}")
        return value

    return parse


def register(subparsers: argparse._SubParsersAction) -> None:
    parent = _connection_options()
    _register_allocate(subparsers, parent)
    _register_finetune(subparsers, parent)
    _register_models(subparsers, parent)
    _register_health(subparsers, parent)
    _register_simulate(subparsers, parent)


def _dump(model: Any) -> None:
    print(json.dumps(model.model_dump(mode="json") if hasattr(model, "model_dump") else model, indent=2))


# --- allocate -------------------------------------------------------------------------


def _register_allocate(subparsers: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    command = subparsers.add_parser(
        "allocate",
        parents=[parent],
        help="allocate one scenario",
        description="POST /allocate with a JSON body from a file or a generated scenario.",
    )
    source = command.add_mutually_exclusive_group(required=True)
    source.add_argument("--input", type=Path, help="JSON request body ('-' for stdin)")
    source.add_argument("--users", type=_positive_int(100_000), help="generate a scenario with N users")
    command.add_argument(
        "--servers",
        type=_positive_int(100_000),
        default=None,
        help="servers in a generated scenario (default: users // 3, at least 1)",
    )
    command.add_argument("--seed", type=int, default=0, help="seed of the generated scenario")
    command.add_argument(
        "--cell",
        action="store_true",
        help="generate from the simulated MEC cell (path loss, real units) instead of U(0,1)",
    )
    source.add_argument(
        "--batch", type=Path, help="JSON file of several cells ({'cells': [...]} or a list) for POST /allocate/batch"
    )
    command.add_argument("--solver", help="solver override (lognn, lognn-refine, local-search, ga, equal-split)")
    command.add_argument("--model-version", help="pin the model version that answers (default: the serving one)")
    command.add_argument(
        "--time-budget-ms", type=float, help="cap on an iterative solver's time, in ms (default: the service's)"
    )
    command.add_argument(
        "--warm-start",
        type=Path,
        help="JSON file with the previous slot's association: [{'user', 'server'}, ...] or {user: server or null}",
    )
    command.add_argument("--json", action="store_true", help="print the raw response")
    command.set_defaults(handler=_guarded(_allocate))


def _load_request(args: argparse.Namespace) -> AllocateRequest:
    from clients.models import AllocateRequest

    if args.input is not None:
        text = sys.stdin.read() if str(args.input) == "-" else args.input.read_text()
        return AllocateRequest.model_validate(json.loads(text))
    from clients import mec_cell

    servers = args.servers or max(1, args.users // 3)
    if args.cell:
        return mec_cell.MecCell(args.users, servers, seed=args.seed).request()
    return mec_cell.uniform_scenario(args.users, servers, seed=args.seed)


def _read_json(path: Path) -> Any:
    return json.loads(sys.stdin.read() if str(path) == "-" else path.read_text())


def _load_batch(path: Path) -> BatchRequest:
    from clients.models import BatchRequest

    loaded = _read_json(path)
    return BatchRequest.model_validate({"cells": loaded} if isinstance(loaded, list) else loaded)


def _allocate(args: argparse.Namespace, client: LognnClient) -> int:
    options = {"solver": args.solver, "model_version": args.model_version, "time_budget_ms": args.time_budget_ms}
    try:
        if args.batch is not None:
            batch = _load_batch(args.batch)
        else:
            request = _load_request(args)
            warm_start = None if args.warm_start is None else _read_json(args.warm_start)
    except (OSError, ValueError) as error:
        print(f"error: cannot read the request: {error}", file=sys.stderr)
        if isinstance(error, InvalidRequest):
            _print_details(error)
        return 2
    if args.batch is not None:
        result = client.allocate_batch(batch, **options)
        if args.json:
            _dump(result)
        else:
            print(batch_table(result))
        return 0 if all(answer is not None for answer in result.answers) else 1
    answer = client.allocate(request, warm_start=warm_start, **options)
    if args.json:
        _dump(answer)
    else:
        print(allocation_table(answer))
    return 0


def batch_table(result: BatchResponse) -> str:
    """One line per cell: its delay figures, or the service's refusal."""
    from clients.models import ErrorItem

    lines = []
    for index, item in enumerate(result.results):
        if isinstance(item, ErrorItem):
            lines.append(f"cell {index}: error {item.code}: {item.message}")
            continue
        delay = item.predicted_delay
        lines.append(
            f"cell {index}: solver {item.solver}, version {item.model_version}, served {delay.served}, "
            f"unserved {len(item.unserved)}, delay mean {_format(delay.mean)}, max {_format(delay.max)}, "
            f"inference {item.inference_ms:.2f} ms"
        )
    return "\n".join(lines)


def _format(value: float) -> str:
    return f"{value:.4g}"


def allocation_table(answer: AllocateResponse) -> str:
    """A per-user table: where each task goes, with power, CPU and delay parts."""
    links: dict[str, list[str]] = {}
    for link in answer.allocations:
        if link.offload > 0:
            where = link.server if link.server is not None else "local"
            links.setdefault(link.user, []).append(
                f"{where}({link.offload:.2f}) p={_format(link.power)} f={_format(link.cpu)}"
            )
    rows = [("user", "delay", "transmission", "computing", "server(offload) power cpu")]
    rows += [
        (
            user.id,
            _format(user.delay),
            _format(user.transmission_delay),
            _format(user.computing_delay),
            ", ".join(links.get(user.id, [])),
        )
        for user in answer.users
    ]
    widths = [max(len(row[k]) for row in rows) for k in range(4)]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(row[:4], widths)) + "  " + row[4] for row in rows]
    delay = answer.predicted_delay
    lines.append(
        f"solver {answer.solver}, model version {answer.model_version}, inference {answer.inference_ms:.2f} ms; "
        f"delay mean {_format(delay.mean)}, total {_format(delay.total)}, max {_format(delay.max)}"
    )
    if answer.unserved:
        lines.append(f"unserved (no link, no local CPU): {', '.join(answer.unserved)}")
    return "\n".join(lines)


# --- finetune -------------------------------------------------------------------------


def _register_finetune(subparsers: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    command = subparsers.add_parser(
        "finetune",
        parents=[parent],
        help="fine-tune the active model and follow the job",
        description="POST /finetune, then follow the job with a progress bar.",
    )
    command.add_argument("--steps", type=_positive_int(1_000_000), help="training steps (default: the service's, 300)")
    command.add_argument("--learning-rate", type=float, help="Adam's learning rate (default: the service's, 1e-3)")
    command.add_argument("--scenarios", type=Path, help="JSON file: a list of /allocate bodies")
    command.add_argument("--no-recent-traffic", action="store_true", help="train on --scenarios only")
    command.add_argument("--poll-interval", type=float, default=0.5, help="seconds between job polls")
    command.add_argument("--wait-timeout", type=float, default=1800.0, help="give up following after this many seconds")
    command.add_argument("--no-wait", action="store_true", help="print the job id and return")
    command.add_argument("--json", action="store_true", help="print the final job record as JSON")
    command.set_defaults(handler=_guarded(_finetune))


def _finetune_request(args: argparse.Namespace) -> FinetuneRequest:
    from clients.models import FinetuneRequest

    scenarios = None
    if args.scenarios is not None:
        loaded = json.loads(args.scenarios.read_text())
        scenarios = loaded["scenarios"] if isinstance(loaded, dict) else loaded
    return FinetuneRequest(
        scenarios=scenarios,
        use_recent_traffic=False if args.no_recent_traffic else None,
        steps=args.steps,
        learning_rate=args.learning_rate,
    )


def _finetune(args: argparse.Namespace, client: LognnClient) -> int:
    try:
        request = _finetune_request(args)
    except (OSError, ValueError, KeyError) as error:
        print(f"error: cannot read the scenarios: {error}", file=sys.stderr)
        return 2
    accepted = client.finetune(request)
    print(f"job {accepted.job_id} accepted ({accepted.status_url})", file=sys.stderr)
    if args.no_wait:
        print(accepted.job_id)
        return 0
    from tqdm import tqdm

    with tqdm(desc=f"finetune {accepted.job_id}", unit="step", file=sys.stderr) as bar:

        def show(job: Job) -> None:
            if job.progress.total and bar.total != job.progress.total:
                bar.total = job.progress.total
            bar.n = job.progress.step
            bar.set_postfix(
                status=job.status, loss=f"{job.loss[-1]:.4g}" if job.loss and job.loss[-1] is not None else "-"
            )

        job = client.wait_for_job(
            accepted.job_id, poll_interval=args.poll_interval, timeout=args.wait_timeout, progress=show
        )
    if args.json:
        _dump(job)
    else:
        print(job_summary(job))
    return 0 if job.status in ("succeeded", "rejected") else 1


def job_summary(job: Job) -> str:
    lines = [f"job {job.job_id}: {job.status}"]
    validation = job.validation
    if validation.active is not None and validation.candidate is not None:
        change = validation.candidate / validation.active - 1 if validation.active else math.nan
        lines.append(
            f"held-out mean delay: active {_format(validation.active)}, "
            f"candidate {_format(validation.candidate)} ({change:+.2%})"
        )
    if validation.reason:
        lines.append(f"publish gate: {validation.decision}: {validation.reason}")
    if job.status == "succeeded":
        lines.append(f"published and activated version {job.model_version}")
    elif job.status == "rejected":
        lines.append("the active version is unchanged")
    if job.error and job.error != validation.reason:
        lines.append(f"error: {job.error}")
    return "\n".join(lines)


# --- models ---------------------------------------------------------------------------


def _register_models(subparsers: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    command = subparsers.add_parser(
        "models",
        parents=[parent],
        help="list model versions or activate one",
        description="GET /models, or POST /models/{version}/activate.",
    )
    command.add_argument("--activate", metavar="VERSION", help="activate this version (roll back or forward)")
    command.add_argument("--json", action="store_true", help="print the raw listing")
    command.set_defaults(handler=_guarded(_models))


def _models(args: argparse.Namespace, client: LognnClient) -> int:
    if args.activate is not None:
        version = client.activate(args.activate)
        if args.json:
            _dump(version)
        else:
            print(f"active version is now {version.version}")
        return 0
    listing = client.models()
    if args.json:
        _dump(listing)
    else:
        print(models_table(listing))
    return 0


def reference_figures(listing: ModelList) -> dict[str, dict[str, float]]:
    """Each version's mean delay (s) per family of the store's fixed reference set.

    A fine-tuned version's manifest carries ``metrics.gate.reference``: per family its own
    figure (``candidate``) and its parent's (``active``), both on the same fixed cells, so a
    parent without a gate of its own gets its figures from its children.
    """
    figures: dict[str, dict[str, float]] = {}
    for entry in listing.versions:
        gate = entry.metrics.get("gate")
        reference = gate.get("reference") if isinstance(gate, dict) else None
        if not isinstance(reference, dict):
            continue
        for family, numbers in reference.items():
            if not isinstance(numbers, dict):
                continue
            for version, key in ((entry.version, "candidate"), (entry.parent, "active")):
                value = numbers.get(key)
                if version is not None and isinstance(value, (int, float)):
                    figures.setdefault(version, {}).setdefault(family, float(value))
    return figures


def models_table(listing: ModelList) -> str:
    """One row per version with its lineage and its mean delay on each family of the store's
    fixed reference set (the same cells for every version, so rows compare); ``*`` marks the
    active version, ``!`` a version the store refuses, ``-`` a figure no manifest holds."""
    figures = reference_figures(listing)
    families = sorted({family for numbers in figures.values() for family in numbers})
    rows = [("", "version", "lineage", "created", *families)]
    for entry in listing.versions:
        marker = "*" if entry.active else ("!" if not entry.good else "")
        own = figures.get(entry.version, {})
        cells = [_format(own[family]) if family in own else "-" for family in families]
        lineage = " <- ".join(entry.lineage or [entry.version])
        rows.append((marker, entry.version, lineage, entry.created_at or "-", *cells))
    widths = [max(len(row[k]) for row in rows) for k in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip() for row in rows]
    if families:
        lines.append("figures: mean delay (s) on the store's fixed reference set, per family")
    else:
        lines.append("no reference-set figures yet: fine-tuned versions record them (metrics.gate)")
    lines.append(f"active {listing.active or '-'}, serving {listing.serving or '-'}")
    return "\n".join(lines)


# --- health ---------------------------------------------------------------------------


def _register_health(subparsers: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    command = subparsers.add_parser(
        "health",
        parents=[parent],
        help="liveness and readiness of the service",
        description="GET /healthz and /readyz; exit 0 only when both are OK.",
    )
    command.add_argument("--json", action="store_true", help="print both answers as JSON")
    command.set_defaults(handler=_guarded(_health))


def _health(args: argparse.Namespace, client: LognnClient) -> int:
    # The fields of client.health() and client.ready() without their pydantic model: the
    # command then imports no pydantic at all (tests/clients/test_import_sets.py).
    from clients.client import health_fields_call

    live, ready = (client._send(health_fields_call(path)) for path in ("/healthz", "/readyz"))
    if args.json:
        print(json.dumps({"healthz": live, "readyz": ready}, indent=2))
    else:
        for name, state in (("healthz", live), ("readyz", ready)):
            extra = "".join(
                f", {key} {value}"
                for key, value in (("model version", state["model_version"]), ("detail", state["detail"]))
                if value
            )
            print(
                f"{name}: {'ok' if state['ok'] else 'NOT OK'} "
                f"(HTTP {state['status_code']}, {state['status'] or '-'}{extra})"
            )
    return 0 if live["ok"] and ready["ok"] else 1


# --- simulate -------------------------------------------------------------------------


def _register_simulate(subparsers: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    from clients.simulate import MAX_STEPS, ControllerConfig

    defaults = ControllerConfig()
    command = subparsers.add_parser(
        "simulate",
        parents=[parent],
        help="run an edge controller over a simulated dynamic MEC cell",
        description="Each slot: move users, churn drones, draw tasks, POST /allocate with the previous "
        "slot's association as warm start; compare with local-search (and time lognn-refine cold and warm) "
        "on sampled slots; fine-tune on the last cells when the gap grows or on a schedule, wait for the "
        "job and keep going.",
    )
    add = command.add_argument
    add("--steps", type=_positive_int(MAX_STEPS), default=defaults.steps, help="slots to simulate")
    add("--users", type=_positive_int(10_000), default=30, help="users in the cell")
    add("--servers", type=_positive_int(1_000), default=8, help="drones at the start")
    add(
        "--arrival-prob",
        type=float,
        default=0.1,
        help="chance a drone arrives each slot; each departs with arrival-prob/servers, "
        "so the fleet hovers around --servers (at most twice that)",
    )
    add("--local-cpu-share", type=float, default=0.5, help="share of users whose device has its own CPU")
    add("--roam-margin", type=float, default=150.0, help="metres users roam beyond the drones' square")
    add("--seed", type=int, default=0, help="seed of the cell")
    add("--solver", default=defaults.solver, help="solver answering every slot")
    add("--reference-solver", default=defaults.reference_solver, help="solver the gap is measured against")
    add(
        "--reference-budget-ms",
        type=float,
        default=defaults.reference_budget_ms,
        help="time budget of each reference answer (it stops earlier at its local optimum)",
    )
    add("--compare-every", type=int, default=defaults.compare_every, help="compare every K slots (0: never)")
    add(
        "--gap-threshold",
        type=float,
        default=defaults.gap_threshold,
        help="fine-tune when the mean relative gap vs the reference exceeds this",
    )
    add("--gap-window", type=_positive_int(1000), default=defaults.gap_window, help="compared slots averaged")
    add("--finetune-every", type=int, default=defaults.finetune_every, help="also fine-tune every S slots (0: off)")
    add("--finetune-steps", type=_positive_int(100_000), help="steps per job (default: the service's, 300)")
    add("--finetune-learning-rate", type=float, help="learning rate of each job (default: the service's, 1e-3)")
    add(
        "--finetune-cells", type=_positive_int(2048), default=defaults.finetune_cells, help="last cells a job trains on"
    )
    add(
        "--min-finetune-cells",
        type=_positive_int(2048),
        default=defaults.min_finetune_cells,
        help="cells seen before a job may start (the gate holds a quarter out and needs 8)",
    )
    add("--max-finetunes", type=int, default=defaults.max_finetunes, help="jobs started at most")
    add("--cooldown", type=int, default=defaults.cooldown, help="slots after a job ends before the next trigger")
    add(
        "--no-wait",
        action="store_true",
        help="keep allocating while a job runs instead of waiting for its outcome",
    )
    add("--no-warm-start", action="store_true", help="do not send the previous slot's association")
    add(
        "--no-refine-comparison",
        action="store_true",
        help="skip timing lognn-refine cold and warm on compared slots",
    )
    add("--shift-at", type=int, default=0, help="slot of a regime shift to harsher propagation (0: none)")
    add(
        "--final-wait",
        type=float,
        default=defaults.final_wait_s,
        help="seconds to wait for a job's outcome (when it starts, and after the last slot)",
    )
    add("--slot-interval", type=float, default=0.0, help="seconds to sleep between slots")
    add("--out", type=Path, default=Path("runs/simulate"), help="folder for the CSV and the PNG")
    command.set_defaults(handler=_guarded(_simulate))


SLOT_HEADER = (
    f"{'slot':>5} {'users':>5} {'srv':>4} {'unsrv':>5} {'delay_s':>10} {'ref_s':>10} {'gap':>8} "
    f"{'infer_ms':>9} {'rtt_ms':>8}  version  event"
)


def slot_line(record: Any) -> str:
    reference = "-" if math.isnan(record.reference_delay) else _format(record.reference_delay)
    gap = "-" if math.isnan(record.gap) else f"{record.gap:+.1%}"
    return (
        f"{record.slot:>5} {record.users:>5} {record.servers:>4} {record.unserved:>5} {_format(record.delay_mean):>10} "
        f"{reference:>10} {gap:>8} {record.inference_ms:>9.2f} {record.round_trip_ms:>8.1f}  "
        f"{record.model_version:<7}  {record.event}"
    )


def _simulate(args: argparse.Namespace, client: LognnClient) -> int:
    from clients import mec_cell, simulate

    try:
        controller_config = simulate.ControllerConfig(
            steps=args.steps,
            solver=args.solver,
            reference_solver=args.reference_solver,
            reference_budget_ms=args.reference_budget_ms,
            compare_every=args.compare_every,
            gap_threshold=args.gap_threshold,
            gap_window=args.gap_window,
            finetune_every=args.finetune_every,
            finetune_steps=args.finetune_steps,
            finetune_learning_rate=args.finetune_learning_rate,
            finetune_cells=args.finetune_cells,
            min_finetune_cells=args.min_finetune_cells,
            max_finetunes=args.max_finetunes,
            cooldown=args.cooldown,
            wait_for_finetune=not args.no_wait,
            final_wait_s=args.final_wait,
            slot_interval_s=args.slot_interval,
            warm_start=not args.no_warm_start,
            compare_refine=not args.no_refine_comparison,
            shift_at=args.shift_at,
        )
        cell_config = mec_cell.CellConfig.steady_fleet(
            args.servers, args.arrival_prob, local_cpu_share=args.local_cpu_share, roam_margin_m=args.roam_margin
        )
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    cell = mec_cell.MecCell(args.users, args.servers, config=cell_config, seed=args.seed)
    print(SLOT_HEADER)
    controller = simulate.EdgeController(
        client,
        cell,
        controller_config,
        on_slot=lambda record: print(slot_line(record), flush=True),
        on_note=lambda note: print(f"# {note}", flush=True),
    )
    result = controller.run()
    csv_path, png_path = args.out / "simulation.csv", args.out / "simulation.png"
    simulate.write_csv(result.records, csv_path)
    simulate.plot(result, png_path)
    summary = result.summary()
    for version, gap in summary["mean_gap_by_version"].items():  # type: ignore[attr-defined]
        print(f"# mean gap of model version {version}: {gap:+.2%}")
    for phase, gap in summary["mean_gap_by_phase"].items():  # type: ignore[attr-defined]
        print(f"# mean gap {phase}: {gap:+.2%}")
    warm: Any = summary["warm_start"]
    if warm:
        print(
            f"# lognn-refine warm-started: median {warm['median_warm_ms']:.1f} ms against {warm['median_cold_ms']:.1f} ms "
            f"cold (ratio {warm['median_time_ratio']:.2f}); no worse on {warm['warm_no_worse']:.0%} of "
            f"{warm['slots']} slots; mean delay {_format(warm['mean_warm_delay'])} warm, "
            f"{_format(warm['mean_cold_delay'])} cold"
        )
    print(f"# summary {json.dumps(summary)}")
    print(f"# wrote {csv_path} and {png_path}")
    return 0


# --- the lognn-client console script ----------------------------------------------------


def version_text() -> str:
    from importlib import metadata

    try:
        version = metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:  # the service's install, which carries this package
        version = "unknown (not installed as lognn-client)"
    return f"lognn {version} ({DISTRIBUTION})"


def build_parser() -> argparse.ArgumentParser:
    parser = HelpfulParser(prog="lognn", description="client commands of the LOGNN allocation service")
    parser.add_argument("--version", action=VersionAction, text=version_text, help="print the version and exit")
    register(parser.add_subparsers(dest="command", required=True, metavar="COMMAND"))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    skip_httpx_cli()
    args = build_parser().parse_args(argv)
    return int(args.handler(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
