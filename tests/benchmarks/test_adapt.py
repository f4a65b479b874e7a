import json

import pytest

from benchmarks import adapt
from model_store import SHIPPED_ROOT
from service.cli import main
from service.infra.storage import open_store, save_checkpoint


def test_the_share_of_the_gap_closed_is_of_the_gap_to_local_search():
    assert adapt.share_closed(1.5, 1.1) == pytest.approx(0.8)
    assert adapt.share_closed(1.2, 1.3) == pytest.approx(-0.5)  # worse after
    assert adapt.share_closed(0.99, 0.98) is None  # no gap to close


def test_a_checkpoint_base_is_published_and_served_in_a_copy_of_the_store(tmp_path):
    shipped = open_store(SHIPPED_ROOT)
    loaded = shipped.load(shipped.active_version())
    path = tmp_path / "base.pt"
    config = {"families": {"paper": 1.0}}
    save_checkpoint(
        {"config": loaded.manifest["config"], "state_dict": loaded.model.state_dict(), "train_config": config}, path
    )
    root = adapt.base_store(str(path))
    try:
        store = open_store(root)
        served = store.active_version()
        assert served not in shipped.version_ids() and (root / "reference.pt").is_file()
        assert store.manifest(served)["training_data"]["train_config"] == config
    finally:
        adapt.servers.remove_store(root)
    with pytest.raises(SystemExit, match="neither a version"):
        adapt.base_store(str(tmp_path / "missing.pt"))


@pytest.mark.live  # a server and its fine-tune job
@pytest.mark.slow  # a server start, 40 requests and a short job: about a minute here
def test_bench_adapt_serves_sends_fine_tunes_and_reports_a_row(tmp_path, capsys):
    results = tmp_path / "adapt.json"
    arguments = ["--family", "paper", "--requests", "40", "--test-cells", "1", "--local-search-budget", "0.02"]
    code = main(["bench", "adapt", *arguments, "--finetune-steps", "3", "--results", str(results)])
    assert code == 0
    assert "| paper |" in capsys.readouterr().out
    [row] = json.loads(results.read_text())["figures"]["rows"]
    assert row["data"] == {"from_body": 0, "from_recent_traffic": 40, "train": 30, "held_out": 10}
    assert row["status"] in ("succeeded", "rejected") and row["reason"]
    assert row["published"] == (row["status"] == "succeeded") and row["steps_run"] <= 3
    assert row["worst_reference"]["family"] and row["before"]["mean_ratio"] > 0 and row["after"]["mean_ratio"] > 0
