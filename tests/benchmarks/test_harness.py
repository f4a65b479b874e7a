import argparse
import json

import pytest

from benchmarks import build_parser
from benchmarks.harness import RESULTS_DIR, add_results_option, cpu_model, write_results


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_results_option(parser, "demo")
    return parser.parse_args(argv)


def test_the_result_file_defaults_to_the_benchmarks_results_folder():
    assert parse([]).results == RESULTS_DIR / "demo.json"
    assert RESULTS_DIR.parent.name == "benchmarks" and RESULTS_DIR.name == "results"
    assert parse(["--no-results"]).results is None


@pytest.mark.parametrize(
    "argv",
    [
        ["quality"],
        ["adapt", "--all"],
        ["http"],
        ["batch"],
        ["scale"],
        ["profile"],
        ["paper"],
        ["local-search"],
        ["refine"],
        ["startup"],
        ["torchrun"],
        ["replicas"],
    ],
)
def test_every_benchmark_has_its_own_result_file(argv):
    assert build_parser().parse_args(argv).results == RESULTS_DIR / f"{argv[0]}.json"


def test_a_rerun_replaces_the_file_with_the_command_time_machine_and_figures(tmp_path):
    args = parse(["--results", str(tmp_path / "deep" / "demo.json")])
    args.command_line = "lognn bench demo --quick"
    write_results(args, {"rows": [{"delay": 1.5}]})
    path = write_results(args, {"rows": [{"delay": 2.5}]})
    assert path == tmp_path / "deep" / "demo.json"
    record = json.loads(path.read_text())
    assert set(record) == {"command", "utc", "machine", "figures"}
    assert record["command"] == "lognn bench demo --quick"
    assert record["utc"].endswith("Z") and record["figures"] == {"rows": [{"delay": 2.5}]}
    assert record["machine"]["cores"] >= 1 and record["machine"]["torch"]


def test_no_results_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = parse(["--no-results"])
    args.command_line = "lognn bench demo"
    assert write_results(args, {"rows": []}) is None
    assert list(tmp_path.iterdir()) == []


def test_the_cpu_model_is_the_first_model_name_of_cpuinfo(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Example CPU @ 2.0GHz\n\nprocessor\t: 1\nmodel name\t: Other\n")
    assert cpu_model(cpuinfo) == "Example CPU @ 2.0GHz"
