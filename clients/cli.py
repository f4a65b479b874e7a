"""Client commands of the ``lognn`` console script: allocate, finetune, models, health, simulate.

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
from collections.abc import Callable
from pathlib import Path
from typing import Any

from clients.client import DEFAULT_BASE_URL, LognnClient
from clients.errors import ApiError, LognnError
from clients.models import AllocateRequest, AllocateResponse, FinetuneRequest, Job, ModelList

Handler = Callable[[argparse.Namespace], int]


def make_client(args: argparse.Namespace) -> LognnClient:
    """The client every command uses (tests replace this to inject a transport)."""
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
    group.add_argument("--retries", type=int, default=3, help="retries on 429/503")
    return parent


def _guarded(handler: Callable[[argparse.Namespace, LognnClient], int]) -> Handler:
    """Open a client, run the command, and turn client errors into a message and exit code 1."""

    def run(args: argparse.Namespace) -> int:
        try:
            with make_client(args) as client:
                return handler(args, client)
        except ApiError as error:
            print(f"error: {error}", file=sys.stderr)
            for detail in error.details:
                print(f"  {json.dumps(detail) if not isinstance(detail, str) else detail}", file=sys.stderr)
            return 1
        except LognnError as error:
            print(f"error: {error}", file=sys.stderr)
            return 1

    return run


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
    command.add_argument("--solver", help="solver override (lognn, lognn-refine, local-search, ga, equal-split)")
    command.add_argument("--json", action="store_true", help="print the raw response")
    command.set_defaults(handler=_guarded(_allocate))


def _load_request(args: argparse.Namespace) -> AllocateRequest:
    if args.input is not None:
        text = sys.stdin.read() if str(args.input) == "-" else args.input.read_text()
        return AllocateRequest.model_validate(json.loads(text))
    from clients import mec_cell

    servers = args.servers or max(1, args.users // 3)
    if args.cell:
        return mec_cell.MecCell(args.users, servers, seed=args.seed).request()
    return mec_cell.uniform_scenario(args.users, servers, seed=args.seed)


def _allocate(args: argparse.Namespace, client: LognnClient) -> int:
    try:
        request = _load_request(args)
    except (OSError, ValueError) as error:
        print(f"error: cannot read the request: {error}", file=sys.stderr)
        return 2
    answer = client.allocate(request, solver=args.solver)
    if args.json:
        _dump(answer)
    else:
        print(allocation_table(answer))
    return 0


def _format(value: float) -> str:
    return f"{value:.4g}"


def allocation_table(answer: AllocateResponse) -> str:
    """A per-user table: where each task goes, with power, CPU and delay parts."""
    links: dict[str, list[str]] = {}
    for link in answer.allocations:
        if link.offload > 0:
            links.setdefault(link.user, []).append(
                f"{link.server}({link.offload:.2f}) p={_format(link.power)} f={_format(link.cpu)}"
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
    return "\n".join(lines)


# --- finetune -------------------------------------------------------------------------


def _register_finetune(subparsers: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    command = subparsers.add_parser(
        "finetune",
        parents=[parent],
        help="fine-tune the active model and follow the job",
        description="POST /finetune, then follow the job with a progress bar.",
    )
    command.add_argument("--steps", type=_positive_int(1_000_000), help="training steps")
    command.add_argument("--learning-rate", type=float)
    command.add_argument("--scenarios", type=Path, help="JSON file: a list of /allocate bodies")
    command.add_argument("--no-recent-traffic", action="store_true", help="train on --scenarios only")
    command.add_argument("--poll-interval", type=float, default=0.5, help="seconds between job polls")
    command.add_argument("--wait-timeout", type=float, default=1800.0, help="give up following after this many seconds")
    command.add_argument("--no-wait", action="store_true", help="print the job id and return")
    command.add_argument("--json", action="store_true", help="print the final job record as JSON")
    command.set_defaults(handler=_guarded(_finetune))


def _finetune_request(args: argparse.Namespace) -> FinetuneRequest:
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
    if job.status == "succeeded":
        lines.append(f"published and activated version {job.model_version}")
    elif job.status == "rejected":
        lines.append("candidate was worse on the held-out scenarios; the active version is unchanged")
    if job.error:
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
    command.add_argument("--json", action="store_true")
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


def models_table(listing: ModelList) -> str:
    """One row per version; ``*`` marks the active one, ``!`` a version the store refuses."""
    rows = [("", "version", "parent", "created", "metrics")]
    for entry in listing.versions:
        numbers = ", ".join(
            f"{key}={_format(value)}"
            for key, value in entry.metrics.items()
            if isinstance(value, (int, float)) and not isinstance(value, bool)
        )
        marker = "*" if entry.active else ("!" if not entry.good else "")
        rows.append((marker, entry.version, entry.parent or "-", entry.created_at or "-", numbers))
    widths = [max(len(row[k]) for row in rows) for k in range(4)]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(row[:4], widths)) + "  " + row[4] for row in rows]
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
    command.add_argument("--json", action="store_true")
    command.set_defaults(handler=_guarded(_health))


def _health(args: argparse.Namespace, client: LognnClient) -> int:
    live, ready = client.health(), client.ready()
    if args.json:
        print(json.dumps({"healthz": live.model_dump(), "readyz": ready.model_dump()}, indent=2))
    else:
        for name, state in (("healthz", live), ("readyz", ready)):
            extra = "".join(
                f", {key} {value}"
                for key, value in (("model version", state.model_version), ("detail", state.detail))
                if value
            )
            print(f"{name}: {'ok' if state.ok else 'NOT OK'} (HTTP {state.status_code}, {state.status or '-'}{extra})")
    return 0 if live.ok and ready.ok else 1


# --- simulate -------------------------------------------------------------------------


def _register_simulate(subparsers: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    from clients.simulate import MAX_STEPS

    command = subparsers.add_parser(
        "simulate",
        parents=[parent],
        help="run an edge controller over a simulated dynamic MEC cell",
        description="Each slot: move users, churn drones, draw tasks, POST /allocate; compare with "
        "local-search on sampled slots; fine-tune on recent traffic when the gap grows or on a schedule.",
    )
    command.add_argument("--steps", type=_positive_int(MAX_STEPS), default=30, help="slots to simulate")
    command.add_argument("--users", type=_positive_int(10_000), default=30)
    command.add_argument("--servers", type=_positive_int(1_000), default=8, help="drones at the start")
    command.add_argument(
        "--arrival-prob",
        type=float,
        default=0.1,
        help="chance a drone arrives each slot; each departs with arrival-prob/servers, "
        "so the fleet hovers around --servers (at most twice that)",
    )
    command.add_argument("--seed", type=int, default=0)
    command.add_argument("--solver", default="lognn")
    command.add_argument("--reference-solver", default="local-search")
    command.add_argument("--compare-every", type=int, default=5, help="compare every K slots (0: never)")
    command.add_argument(
        "--gap-threshold",
        type=float,
        default=0.10,
        help="fine-tune when the mean relative gap vs the reference exceeds this",
    )
    command.add_argument("--gap-window", type=_positive_int(1000), default=3, help="compared slots averaged")
    command.add_argument("--finetune-every", type=int, default=0, help="also fine-tune every S slots (0: off)")
    command.add_argument("--finetune-steps", type=_positive_int(100_000), default=50)
    command.add_argument("--max-finetunes", type=int, default=3)
    command.add_argument("--cooldown", type=int, default=5, help="slots after a job ends before the next trigger")
    command.add_argument(
        "--final-wait", type=float, default=120.0, help="seconds to wait for a job still running after the last slot"
    )
    command.add_argument("--slot-interval", type=float, default=0.0, help="seconds to sleep between slots")
    command.add_argument("--out", type=Path, default=Path("runs/simulate"), help="folder for the CSV and the PNG")
    command.set_defaults(handler=_guarded(_simulate))


SLOT_HEADER = f"{'slot':>5} {'users':>5} {'srv':>4} {'delay_s':>10} {'ref_s':>10} {'gap':>8} {'infer_ms':>9} {'rtt_ms':>8}  version  event"


def slot_line(record: Any) -> str:
    reference = "-" if math.isnan(record.reference_delay) else _format(record.reference_delay)
    gap = "-" if math.isnan(record.gap) else f"{record.gap:+.1%}"
    return (
        f"{record.slot:>5} {record.users:>5} {record.servers:>4} {_format(record.delay_mean):>10} {reference:>10} "
        f"{gap:>8} {record.inference_ms:>9.2f} {record.round_trip_ms:>8.1f}  {record.model_version:<7}  {record.event}"
    )


def _simulate(args: argparse.Namespace, client: LognnClient) -> int:
    from clients import mec_cell, simulate

    try:
        controller_config = simulate.ControllerConfig(
            steps=args.steps,
            solver=args.solver,
            reference_solver=args.reference_solver,
            compare_every=args.compare_every,
            gap_threshold=args.gap_threshold,
            gap_window=args.gap_window,
            finetune_every=args.finetune_every,
            finetune_steps=args.finetune_steps,
            max_finetunes=args.max_finetunes,
            cooldown=args.cooldown,
            final_wait_s=args.final_wait,
            slot_interval_s=args.slot_interval,
        )
        cell_config = mec_cell.CellConfig.steady_fleet(args.servers, args.arrival_prob)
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
    print(f"# summary {json.dumps(result.summary())}")
    print(f"# wrote {csv_path} and {png_path}")
    return 0
