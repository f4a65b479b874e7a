import argparse
import json
import sys

import pytest
import torch

from service.commands.train import register
from service.core.data import FAMILIES, paper_scenario
from service.core.evaluation import model_mean_delay as mean_delay
from service.core.model import LOGNN, LOGNNConfig
from service.core.postprocess import allocate
from service.core.problem import Params, Scenario, collate, evaluate
from service.core.training import Callback, TrainConfig, fit, training_loss, validation_metrics
from service.infra.storage import Checkpointing, load_checkpoint, open_store

SMALL_FAMILIES = {"paper": 1.0, "pathloss": 1.0, "hotspots": 1.0}
TINY = dict(batch_size=8, learning_rate=3e-3, held_out=2, eval_every=10, target_links=200, families=SMALL_FAMILIES)


def tiny_model() -> LOGNN:
    torch.manual_seed(0)
    return LOGNN(LOGNNConfig(hidden=16))


def test_a_short_training_run_lowers_the_held_out_loss():
    config = TrainConfig(steps=40, **TINY)
    model = tiny_model()
    validation = config.validation_set()
    before = validation_metrics(model, validation, config)
    result = fit(model, config.mixture(), config, validation)
    model.load_state_dict(result.best_state)
    after = validation_metrics(model, validation, config)
    assert after["loss"] < before["loss"]
    assert result.best_metrics["score"] == min(entry["score"] for entry in result.history)
    assert [entry["step"] for entry in result.history] == [10, 20, 30, 40]


@pytest.mark.parametrize(
    "scenario",
    [
        Scenario.from_dense([0.5, 0.7], [0.4, 0.9], [[1e-14, 1e-13], [1e-15, 1e-14]]),  # h -> 0
        Scenario.from_dense([1e-9, 0.5], [0.4, 0.9], [[0.3, 0.8], [0.6, 0.1]]),  # a tiny task
        Scenario.from_dense([0.5], [0.4, 0.9, 0.2], [[0.3, 0.8, 1e-12]]),  # a single user
        Scenario.from_dense([0.5, 0.2, 0.9], [0.4], [[0.3], [1e-13], [0.5]]),  # a single server
        Scenario.from_dense(
            [2e6, 5e5],
            [3e9, 1e9],
            [[1e-11, 3e-12], [5e-13, 2e-11]],
            Params(bandwidth=1e6, noise_power=1e-13, cycles_per_bit=500, p_max=0.2),
        ),  # real units
    ],
)
def test_gradients_stay_finite_on_extreme_inputs(scenario):
    model = tiny_model()
    loss = training_loss(
        model, collate([scenario, paper_scenario(3, 2, torch.Generator().manual_seed(0))]), TrainConfig()
    )
    loss.backward()
    assert torch.isfinite(loss)
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None and bool(torch.isfinite(parameter.grad).all()), name


class StopAt(Callback):
    def __init__(self, step: int) -> None:
        self.step, self.seen = step, 0

    def on_step(self, step: int, total: int, loss: float) -> None:
        self.seen = step

    def should_stop(self) -> bool:
        return self.seen >= self.step


def test_a_resumed_run_ends_exactly_where_an_uninterrupted_run_does(tmp_path):
    config = TrainConfig(steps=20, **TINY)
    validation = config.validation_set()[:2]
    straight = tiny_model()
    fit(straight, config.mixture(), config, validation)

    interrupted = tiny_model()
    fit(interrupted, config.mixture(), config, validation, [Checkpointing(tmp_path, config), StopAt(10)])
    checkpoint = load_checkpoint(tmp_path / "checkpoint.pt")
    assert checkpoint["step"] == 10
    resumed = tiny_model()
    result = fit(resumed, config.mixture(), config, validation, resume=checkpoint)
    for name, tensor in straight.state_dict().items():
        assert torch.equal(tensor, resumed.state_dict()[name]), name
    assert [entry["step"] for entry in result.history] == [10, 20]


def test_fit_samples_batches_from_a_fixed_list_of_scenarios():
    generator = torch.Generator().manual_seed(5)
    scenarios = [paper_scenario(6, 2, generator) for _ in range(5)]
    steps = []

    class Record(Callback):
        def on_step(self, step: int, total: int, loss: float) -> None:
            steps.append((step, total, loss))

    config = TrainConfig(steps=3, batch_size=4, eval_every=100)
    result = fit(tiny_model(), scenarios, config, callbacks=[Record()])
    assert [(s, t) for s, t, _ in steps] == [(1, 3), (2, 3), (3, 3)]
    assert all(torch.isfinite(torch.tensor(loss)) for _, _, loss in steps)
    assert result.history[-1]["step"] == 3 and result.best_state


def test_mean_delay_is_the_exact_objective_of_the_allocator():
    model = tiny_model().eval()
    scenarios = [paper_scenario(5, 2, torch.Generator().manual_seed(s)) for s in range(3)]
    expected = (
        sum(
            evaluate(s, allocate(model, s.as_batch(), "associate", floor=False).scenario(s.as_batch(), 0)).mean
            for s in scenarios
        )
        / 3
    )
    assert mean_delay(model, scenarios, "associate") == pytest.approx(expected, rel=1e-12)


def test_train_command_writes_a_loadable_best_checkpoint_and_publishes(tmp_path):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    config_file = tmp_path / "config.json"
    config_file.write_text(json.dumps({"model": {"hidden": 16}, "held_out": 4}))
    args = parser.parse_args(
        [
            "train",
            "--quick",
            "--config",
            str(config_file),
            "--steps",
            "6",
            "--eval-every",
            "3",
            "--out",
            str(tmp_path / "run"),
            "--publish",
            str(tmp_path / "store"),
        ]
    )
    assert args.handler(args) == 0
    best = load_checkpoint(tmp_path / "run" / "best.pt")
    assert best["config"]["hidden"] == 16 and best["metrics"]["step"] in (3, 6)
    store = open_store(tmp_path / "store")
    loaded = store.active()
    assert loaded.manifest["metrics"]["held_out_mean_delay"] == pytest.approx(best["metrics"]["mean_delay"])
    assert loaded.manifest["training_data"]["steps_run"] == 6


def test_a_finished_run_resumed_publishes_its_last_weights_with_its_command(tmp_path, monkeypatch):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    run = ["train", "--quick", "--steps", "6", "--eval-every", "3", "--out", str(tmp_path / "run")]
    assert parser.parse_args(run).handler(parser.parse_args(run)) == 0
    last = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    publish = [*run, "--resume", "--publish", str(tmp_path / "store"), "--publish-weights", "final"]
    monkeypatch.setattr(sys, "argv", ["/venv/bin/lognn", *publish])
    args = parser.parse_args(publish)
    assert args.handler(args) == 0
    loaded = open_store(tmp_path / "store").active()
    for name, tensor in last["state_dict"].items():
        assert torch.equal(loaded.model.state_dict()[name], tensor), name
    assert loaded.manifest["metrics"]["published_weights"] == "final"
    assert loaded.manifest["metrics"]["published_step"] == 6
    assert loaded.manifest["training_data"]["command"].startswith("lognn train --quick")


def test_mixture_groups_are_valid_training_batches():
    config = TrainConfig(**TINY)
    generator = torch.Generator().manual_seed(0)
    for _ in range(5):
        group = config.mixture()(generator)
        assert 2 <= len(group) <= config.batch_size
        loss = training_loss(tiny_model(), collate(group), config)
        assert torch.isfinite(loss)


def test_the_validation_set_holds_every_family_of_the_mix():
    config = TrainConfig(held_out=2, families={name: 1.0 for name in FAMILIES})
    assert len(config.validation_set()) == 2 * len(FAMILIES)
    assert [s.num_links for s in config.validation_set()] == [s.num_links for s in config.validation_set()]


def test_unknown_families_are_refused():
    with pytest.raises(ValueError, match="unknown families"):
        TrainConfig(families={"paper": 1.0, "moon": 1.0})


def test_train_init_rebuilds_the_checkpoints_own_architecture(tmp_path):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    small = tmp_path / "small.json"
    small.write_text(json.dumps({"model": {"hidden": 16}, "held_out": 4}))
    first = ["train", "--quick", "--config", str(small), "--steps", "2", "--eval-every", "2"]
    args = parser.parse_args([*first, "--out", str(tmp_path / "first")])
    assert args.handler(args) == 0
    # The second run's own config asks for the default hidden size; --init must win.
    args = parser.parse_args(
        [
            "train",
            "--quick",
            "--steps",
            "2",
            "--eval-every",
            "2",
            "--out",
            str(tmp_path / "second"),
            "--init",
            str(tmp_path / "first" / "best.pt"),
        ]
    )
    assert args.handler(args) == 0
    assert load_checkpoint(tmp_path / "second" / "best.pt")["config"]["hidden"] == 16
