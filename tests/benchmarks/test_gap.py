import json

from service.cli import main


def test_bench_gap_reports_every_stage_and_the_default_beats_its_moves(tmp_path, capsys):
    results = tmp_path / "gap.json"
    code = main(
        [
            "bench",
            "gap",
            "--families",
            "pathloss_alpha",
            "--cells",
            "2",
            "--rounds",
            "1",
            "12",
            "--results",
            str(results),
        ]
    )
    assert code == 0
    assert "| pathloss_alpha | 2 |" in capsys.readouterr().out
    record = json.loads(results.read_text())
    assert record["command"].startswith("lognn bench gap --families pathloss_alpha")
    row = record["figures"]["families"][0]
    assert row["cells"] == 2
    # The default pipeline is the 12 rounds of moves, then power control that never worsens a server.
    assert row["default"]["mean"] <= row["moves x12"]["mean"] * (1 + 1e-12)
    assert row["default"]["worst"] <= row["moves x12"]["worst"] * (1 + 1e-12)
    means = [row[name]["mean"] for name in ("network", "moves x1", "moves x12", "default")]
    assert all(0.5 < mean < 10 for mean in means) and row["search assoc."]["mean"] > 0.5
    assert 0 <= row["agree network"]["worst"] <= row["agree network"]["mean"] <= 1
