import math

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from service.core.data import paper_scenario
from service.core.model import LOGNN, LOGNNConfig
from service.core.training import (
    FineTuneRecipe,
    PublishGate,
    TrainConfig,
    fine_tune,
    fine_tune_config,
    fit,
    split_held_out,
)
from service.core.training.distributed import (
    ProcessGroup,
    World,
    combine_means,
    rank_config,
    rank_seed,
    resume_generator_state,
    shard,
    threads_per_process,
)
from service.core.training.finetune import training_batches


def test_the_world_comes_from_torchruns_environment():
    assert World.from_env({}) == World(rank=0, size=1, local_rank=0)
    world = World.from_env({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1"})
    assert (world.rank, world.size, world.local_rank) == (3, 4, 1)
    assert world.distributed and not world.is_main
    assert World().is_main and not World().distributed


def test_a_rank_outside_the_world_is_refused():
    with pytest.raises(ValueError):
        World.from_env({"RANK": "2", "WORLD_SIZE": "2"})
    with pytest.raises(ValueError):
        World(rank=0, size=0)


@pytest.mark.parametrize(("items", "size"), [(10, 2), (10, 3), (7, 4), (3, 3), (1, 2)])
def test_rank_shards_are_disjoint_and_cover_every_item(items, size):
    values = list(range(items))
    shards = [shard(values, World(rank, size)) for rank in range(size)]
    seen = [value for part in shards for value in part]
    assert sorted(seen) == values  # every item once: disjoint and covering
    assert max(map(len, shards)) - min(map(len, shards)) <= 1  # dealt out evenly


def test_world_size_one_is_a_no_op():
    config = TrainConfig(batch_size=32, target_links=10_000, replay_ratio=0.5)
    world = World()
    assert rank_config(config, world) is config
    assert shard(["a", "b", "c"], world) == ["a", "b", "c"]
    assert rank_seed(17, world) == 17
    assert threads_per_process(8, world) == 8
    group = ProcessGroup(world)
    model = torch.nn.Linear(2, 1)
    assert group.wrap(model) is model
    assert group.mean(2.5) == 2.5 and group.any(True) and not group.any(False)
    assert group.gather({"x": 1}) == [{"x": 1}]
    group.barrier()  # no process group exists: must not need one


def test_a_rank_draws_its_part_of_the_global_batch_with_the_same_schedule():
    config = TrainConfig(steps=500, learning_rate=3e-4, batch_size=33, target_links=10_001, replay_ratio=0.5)
    part = rank_config(config, World(rank=1, size=2))
    assert (part.batch_size, part.target_links, part.replay_ratio) == (17, 5001, 0.5)
    assert (part.steps, part.learning_rate, part.final_lr_fraction) == (500, 3e-4, config.final_lr_fraction)
    assert rank_config(TrainConfig(batch_size=2), World(0, 4)).batch_size == 1


def test_per_rank_batches_keep_the_whole_batch_on_every_rank():
    config = TrainConfig(batch_size=32, target_links=10_000, data_parallel_batch="per-rank")
    assert rank_config(config, World(1, 2)) is config
    with pytest.raises(ValueError):
        TrainConfig(data_parallel_batch="halved")


def test_every_rank_has_its_own_seed_and_rank_zero_keeps_the_runs():
    seeds = [rank_seed(5, World(rank, 4)) for rank in range(4)]
    assert seeds[0] == 5 and len(set(seeds)) == 4
    assert rank_seed(0, World(1, 2)) != rank_seed(1, World(0, 2))


def test_threads_divide_the_cores_between_the_processes():
    assert threads_per_process(2, World(0, 2)) == 1
    assert threads_per_process(16, World(2, 3)) == 5
    assert threads_per_process(1, World(0, 4)) == 1


def test_combined_shard_means_are_the_mean_over_the_union():
    values = [[1.0, 2.0, 4.0], [8.0], []]
    parts = [({"loss": sum(v) / len(v), "score": -sum(v) / len(v)}, len(v)) if v else ({}, 0) for v in values]
    combined = combine_means(parts)
    assert combined["loss"] == pytest.approx(15.0 / 4) and combined["score"] == pytest.approx(-15.0 / 4)
    assert math.isinf(combine_means([({"score": math.inf}, 1), ({"score": 1.0}, 2)])["score"])
    with pytest.raises(ValueError):
        combine_means([({}, 0), ({}, 0)])


def test_a_resumed_rank_takes_its_own_stream_or_a_fresh_one_at_another_size():
    streams = [torch.Generator().manual_seed(seed).get_state() for seed in (1, 2)]
    checkpoint = {"generator": streams[0], "rank_generators": streams}
    assert torch.equal(resume_generator_state(checkpoint, World(1, 2)), streams[1])
    assert torch.equal(resume_generator_state(checkpoint, World(0, 3)), streams[0])
    assert resume_generator_state(checkpoint, World(2, 3)) is None
    single = {"generator": streams[0]}  # a one-process checkpoint, before rank streams existed
    assert torch.equal(resume_generator_state(single, World()), streams[0])


TINY = dict(steps=4, batch_size=4, eval_every=2, learning_rate=3e-3, held_out=1, target_links=120)


def _train_one_rank(rank: int, size: int, init_file: str, out: str) -> None:
    """One rank of a gloo world on a shared file: a short ``fit`` on a fixed list and on a sampler."""
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=size)
    try:
        world = World(rank, size)
        group = ProcessGroup(world)
        config = TrainConfig(**TINY, families={"paper": 1.0})
        scenarios = [paper_scenario(6, 2, torch.Generator().manual_seed(seed)) for seed in range(8)]
        torch.manual_seed(rank)  # different initial weights: DDP must broadcast rank 0's
        model = LOGNN(LOGNNConfig(hidden=8))
        drawn: list[int] = []

        def sampler(generator: torch.Generator) -> list:
            cells = rank_config(config, world).mixture()(generator)
            drawn.append(cells[0].num_links)
            return cells

        listed = fit(model, scenarios, config, group=group)
        sampled = fit(model, sampler, config, config.validation_set(), group=group)
        torch.save({"listed": listed.best_state, "history": sampled.history, "drawn": drawn}, f"{out}/{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.mark.live  # two spawned ranks
def test_two_ranks_train_one_model_on_different_data(tmp_path):
    mp.spawn(_train_one_rank, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    first, second = (torch.load(tmp_path / f"{rank}.pt", weights_only=True) for rank in (0, 1))
    for name, tensor in first["listed"].items():
        assert torch.equal(tensor, second["listed"][name]), name
    # The same averaged losses and combined figures (each rank times itself).
    figures = [
        [{k: v for k, v in entry.items() if k != "elapsed_s"} for entry in r["history"]] for r in (first, second)
    ]
    assert figures[0] == figures[1]
    assert [entry["step"] for entry in first["history"]] == [2, 4]
    assert first["drawn"] != second["drawn"]  # each rank drew its own cells


def _fine_tune_one_rank(rank: int, size: int, init_file: str, out: str) -> None:
    """One rank of a data-parallel fine-tune of a tiny model on paper traffic with replay."""
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=size)
    try:
        generator = torch.Generator().manual_seed(3)
        traffic = [paper_scenario(6, 2, generator) for _ in range(12)]
        train, held_out = split_held_out(traffic, 0.5, seed=0)
        recipe = FineTuneRecipe(steps=4, learning_rate=1e-3, evaluations=2)
        config = fine_tune_config(
            seed=0, threads=1, train_count=len(train), recipe=recipe, replay_families={"paper": 1.0}
        )
        torch.manual_seed(0)
        base = LOGNN(LOGNNConfig(hidden=8))
        outcome = fine_tune(
            base, train, held_out, config, gate=PublishGate(min_held_out=2), group=ProcessGroup(World(rank, size))
        )
        torch.save(
            {"candidate": outcome.candidate.state_dict(), "report": outcome.report.as_record()}, f"{out}/{rank}.pt"
        )
    finally:
        dist.destroy_process_group()


@pytest.mark.live  # two spawned ranks
@pytest.mark.slow  # two spawned ranks through a whole fine-tune and its gate: about 20 s here
def test_a_data_parallel_fine_tune_gives_every_rank_the_same_candidate_and_decision(tmp_path):
    mp.spawn(_fine_tune_one_rank, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    first, second = (torch.load(tmp_path / f"{rank}.pt", weights_only=True) for rank in (0, 1))
    for name, tensor in first["candidate"].items():
        assert torch.equal(tensor, second["candidate"][name]), name
    assert first["report"] == second["report"]


def test_a_ranks_fine_tune_batches_are_its_share_of_the_traffic_and_the_replay():
    traffic = [paper_scenario(4, 2, torch.Generator().manual_seed(seed)) for seed in range(6)]
    config = TrainConfig(batch_size=4, replay_ratio=0.5)
    sampler = training_batches(traffic, config, World(1, 2))
    assert list(sampler.traffic) == traffic[1::2] and sampler.batch_size == 2
    assert sampler.replay.max_cells == 2 and sampler.replay_ratio == 0.5
    assert training_batches(traffic, TrainConfig(replay_ratio=0), World(1, 2)) is traffic  # fit shards lists
