"""Traffic files: sampled, bounded and rotated per replica, atomic, tensors only, read as a union."""

import random

import torch

from service.cluster.traffic import TrafficRecorder, prune_stale_replicas, read_traffic
from service.core.data import paper_scenario


def cells(count: int, seed: int = 0) -> list:
    generator = torch.Generator().manual_seed(seed)
    return [paper_scenario(6, 2, generator) for _ in range(count)]


def test_files_are_bounded_rotated_and_hold_the_newest_cells(tmp_path):
    recorder = TrafficRecorder(tmp_path, "r1", sample=1.0, cells_per_file=3, max_files=2)
    scenarios = cells(10)
    for scenario in scenarios:
        recorder.offer(scenario)
    recorder.flush()  # 3 + 3 + 3 written by the background thread, then the 1 left over
    files = recorder.files()
    assert len(files) == 2  # four were written, the two oldest removed
    assert not [path for path in (tmp_path / "traffic" / "r1").iterdir() if path.suffix != ".pt"]
    read, sources = read_traffic(tmp_path, limit=100)
    assert sources == {"r1": 4}
    # The newest file (the last cell) first, then the one before it (cells 6, 7, 8).
    expected = [scenarios[9], scenarios[6], scenarios[7], scenarios[8]]
    assert [cell.gain.tolist() for cell in read] == [cell.gain.tolist() for cell in expected]
    recorder.close()


def test_every_file_loads_without_unpickling(tmp_path):
    recorder = TrafficRecorder(tmp_path, "r1", sample=1.0, cells_per_file=2, max_files=4)
    for scenario in cells(2):
        recorder.offer(scenario)
    recorder.close()
    [path] = recorder.files()
    stored = torch.load(path, weights_only=True)
    assert stored["format"] == 1 and len(stored["cells"]) == 2
    assert all(isinstance(value, torch.Tensor) for cell in stored["cells"] for value in cell.values())


def test_the_union_spans_replicas_up_to_the_limit_and_skips_torn_files(tmp_path):
    for replica, seed in (("a", 1), ("b", 2)):
        recorder = TrafficRecorder(tmp_path, replica, sample=1.0, cells_per_file=4, max_files=4)
        for scenario in cells(4, seed):
            recorder.offer(scenario)
        recorder.close()
    (tmp_path / "traffic" / "b" / "99999999999999999999.pt").write_bytes(b"torn")
    read, sources = read_traffic(tmp_path, limit=100)
    assert sources == {"a": 4, "b": 4} and len(read) == 8
    read, sources = read_traffic(tmp_path, limit=5)
    assert len(read) == 5 and sum(sources.values()) == 5


def test_sampling_keeps_about_the_fraction_asked(tmp_path):
    recorder = TrafficRecorder(tmp_path, "r", sample=0.25, cells_per_file=1000, max_files=1, rng=random.Random(0))
    scenario = cells(1)[0]
    for _ in range(400):
        recorder.offer(scenario)
    recorder.flush()
    kept = len(read_traffic(tmp_path, limit=1000)[0])
    assert 60 <= kept <= 140
    off = TrafficRecorder(tmp_path, "off", sample=0.0, cells_per_file=1, max_files=1)
    off.offer(scenario)
    off.close()
    assert off.files() == []
    recorder.close()


def test_silent_replicas_are_pruned(tmp_path):
    recorder = TrafficRecorder(tmp_path, "gone", sample=1.0, cells_per_file=1, max_files=2)
    recorder.offer(cells(1)[0])
    recorder.close()
    assert prune_stale_replicas(tmp_path, max_age_s=3600) == []
    assert prune_stale_replicas(tmp_path, max_age_s=-1) == [tmp_path / "traffic" / "gone"]
    assert read_traffic(tmp_path, limit=10) == ([], {})
