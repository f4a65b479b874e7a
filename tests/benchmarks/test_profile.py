from types import SimpleNamespace

from benchmarks.cells import dense_cell, request_bytes, sparse_cell
from benchmarks.profile import STAGES, one_request
from model_store import SHIPPED_ROOT
from service.infra.settings import Settings
from service.infra.storage import open_store
from service.solvers import SOLVERS


def test_one_request_times_every_stage_of_the_real_path_once():
    model = open_store(SHIPPED_ROOT).active().model.eval()
    service = SimpleNamespace(solvers=SOLVERS, settings=Settings())
    for raw in (request_bytes(dense_cell(9, 3), True), request_bytes(sparse_cell(40, 10, 4), False)):
        times: dict[str, list[float]] = {stage: [] for stage in STAGES}
        one_request(raw, service, model, times)
        assert all(len(seconds) == 1 and seconds[0] >= 0 for seconds in times.values()), times


def test_the_tables_show_each_figure():
    from benchmarks.profile import markdown

    stages = {"payload": "p", "links": 9, "ms": dict.fromkeys(STAGES, 0.5), "total_ms": 0.5 * len(STAGES)}
    moves = {"payload": "p", "links": 9, "rounds": 3, "compiled_ms": 0.2}
    forward = {"payload": "p", "links": 9, "ms": {"no_grad": 1.25, "torch.compile": 0.75}, "compile_first_call_s": 4.0}
    lines = markdown({"stages": [stages], "moves": [moves], "forward": [forward]}).splitlines()
    assert lines[2] == "| p | 9 | " + " | ".join(["0.50"] * len(STAGES)) + f" | {0.5 * len(STAGES):.2f} |"
    assert "| p | 9 | 3 | 0.20 |" in lines
    assert lines[-1] == "| p | 9 | 1.25 | 0.75 (first call 4.0 s) |"


def test_the_forward_table_puts_the_compiled_engine_beside_torch():
    from benchmarks.profile import markdown

    forward = {"payload": "p", "links": 9, "ms": {"no_grad": 2.0, "inference_mode": 1.5, "compiled engine": 0.25}}
    lines = markdown({"stages": [], "moves": [], "forward": [forward]}).splitlines()
    assert lines[-3] == "| payload | links | no_grad ms | inference_mode ms | compiled engine ms |"
    assert lines[-1] == "| p | 9 | 2.00 | 1.50 | 0.25 |"
