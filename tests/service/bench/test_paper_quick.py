"""The quick paper benchmark end to end, through the ``lognn`` command line, at toy sizes."""

import json

from service.cli import main


def test_quick_paper_bench_writes_tables_and_plots(tmp_path, capsys):
    results = tmp_path / "paper.json"
    code = main(
        [
            "bench",
            "paper",
            "--quick",
            "--out",
            str(tmp_path),
            "--json",
            str(results),
            "--servers",
            "2",
            "3",
            "--instances",
            "1",
            "--ga-population",
            "8",
            "--ga-generations",
            "3",
            "--mlp-samples",
            "8",
            "--mlp-epochs",
            "1",
            "--mlp-di-samples",
            "8",
            "--mlp-di-epochs",
            "1",
            "--comparison-train",
            "8",
            "--comparison-test",
            "4",
            "--comparison-epochs",
            "1",
            "--label-generations",
            "2",
            "--fallback-steps",
            "2",
            "--model-store",
            str(tmp_path / "store"),
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "(Table IV)" in printed and "(Table V)" in printed and "(Table III)" in printed
    assert "STAND-IN" in printed  # the empty store forces the clearly labelled stand-in model
    for name in ("paper_delay_vs_m.png", "paper_delay_inference_vs_m.png", "paper_convergence.png"):
        assert (tmp_path / name).read_bytes().startswith(b"\x89PNG")
    data = json.loads(results.read_text())
    assert set(data["entries"]) == {"3", "2"}
    for rows in data["entries"].values():
        assert set(rows) == {
            "LOGNN",
            "LOGNN (paper heads)",
            "lognn-refine",
            "local-search",
            "GA",
            "MLP(TR)",
            "MLP(DI)",
            "equal-split",
        }
        for row in rows.values():
            for entry in row.values():
                assert entry["infeasible"] == 0 and len(entry["delays"]) == 1
    assert len(data["training"]) == 6
