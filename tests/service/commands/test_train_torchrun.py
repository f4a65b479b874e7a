"""``lognn train`` under torchrun: which rank writes, and a real 2-process run that resumes."""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import service
from service.commands.train import ProgressBar, config_from_args, rank_callbacks, register
from service.core.training import TimeLimit, TrainConfig
from service.core.training.distributed import World
from service.infra.storage import Checkpointing, load_checkpoint

SOURCE_ROOT = Path(service.__file__).resolve().parent.parent


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return parser.parse_args(["train", *argv])


def test_only_rank_zero_writes_the_run_directory_and_every_rank_keeps_the_time_limit(tmp_path):
    args = parse("--out", str(tmp_path), "--time-limit", "60")
    main = rank_callbacks(args, TrainConfig(), World(0, 2))
    other = rank_callbacks(args, TrainConfig(), World(1, 2))
    assert [type(c) for c in main] == [ProgressBar, Checkpointing, TimeLimit]
    assert [type(c) for c in other] == [TimeLimit]


def test_epochs_count_the_cells_of_every_rank_that_draws_a_whole_batch():
    split = parse("--epochs", "1", "--batch-size", "32")
    per_rank = parse("--epochs", "1", "--batch-size", "32", "--data-parallel-batch", "per-rank")
    assert config_from_args(split, world=World(0, 2)).steps == 64  # 2048 cells / 32 per step
    assert config_from_args(per_rank, world=World(0, 2)).steps == 32  # 2 ranks x 32 cells per step
    assert config_from_args(per_rank).steps == 64


def torchrun_train(out: Path, *flags: str) -> list[str]:
    """Run ``lognn train --quick`` as 2 torchrun processes; the lines it printed on stdout."""
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2"]
    command += ["-m", "service", "train", "--quick", "--out", str(out), *flags]
    env = dict(os.environ, PYTHONPATH=str(SOURCE_ROOT), GLOO_SOCKET_IFNAME="lo", OMP_NUM_THREADS="1")
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout.strip().splitlines()


@pytest.mark.live  # two torchrun ranks
@pytest.mark.slow
def test_two_torchrun_processes_checkpoint_and_publish_once_and_resume_where_an_uninterrupted_run_ends(tmp_path):
    flags = ("--steps", "8", "--eval-every", "4")
    # Interrupted after its first step (a zero time limit), then resumed to the end.
    lines = torchrun_train(tmp_path / "resumed", *flags, "--time-limit", "0")
    summaries = [json.loads(line) for line in lines if line.startswith("{")]
    assert len(summaries) == 1 and summaries[0]["processes"] == 2  # rank 0 alone reports
    first = load_checkpoint(tmp_path / "resumed" / "checkpoint.pt")
    assert first["step"] == 1
    streams = first["rank_generators"]
    assert len(streams) == 2 and not torch.equal(streams[0], streams[1])
    assert sorted(p.name for p in (tmp_path / "resumed").iterdir()) == ["best.pt", "checkpoint.pt", "history.json"]
    torchrun_train(tmp_path / "resumed", *flags, "--resume")
    lines = torchrun_train(tmp_path / "straight", *flags, "--publish", str(tmp_path / "store"))
    assert [line for line in lines if line.startswith("published")] == [
        f"published version 1 into {tmp_path / 'store'}"
    ]
    assert sorted(p.name for p in (tmp_path / "store" / "versions").iterdir()) == ["1"]  # rank 0 alone published
    resumed = load_checkpoint(tmp_path / "resumed" / "checkpoint.pt")
    straight = load_checkpoint(tmp_path / "straight" / "checkpoint.pt")
    assert resumed["step"] == straight["step"] == 8
    assert [entry["step"] for entry in resumed["history"]] == [1, 4, 8]
    for name, tensor in straight["state_dict"].items():
        assert torch.equal(tensor, resumed["state_dict"][name]), name


def test_the_progress_bar_writes_a_log_seldom_rather_than_every_step(capsys):
    bar = ProgressBar()
    for step in range(1, 201):
        bar.on_step(step, 200, loss=1.0 / step)
    bar.on_end(None)
    written = capsys.readouterr().err
    # The first and the final state only: 200 fast steps are well inside one update interval.
    assert 1 <= written.count("\r") + written.count("\n") <= 3, written
    assert "200/200" in written
