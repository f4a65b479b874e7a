"""The solver pool: processes start at their solver's first request, or in the background."""

import multiprocessing
from concurrent.futures import Future
from dataclasses import replace
from typing import ClassVar

import pytest
from fastapi.testclient import TestClient

import service.serving.isolation as isolation
import service.solvers.refine as refine_module
from service.api.app import create_app
from service.infra.settings import Settings
from service.serving.isolation import SolverPool
from tests.service.api.conftest import wait_ready
from tests.service.api.payloads import dense_body


class UnwaitedFuture(Future):
    """A warm-up that never finishes; waiting on it is the failure this test looks for."""

    def result(self, timeout=None):
        raise AssertionError("prestart waited for a solver process")


class RecordingExecutor:
    """Stands in for a ProcessPoolExecutor: records what is submitted, runs nothing."""

    made: ClassVar[list["RecordingExecutor"]] = []

    def __init__(self, size, **_options) -> None:
        self.size, self.submitted = size, []
        RecordingExecutor.made.append(self)

    def submit(self, fn, *args):
        self.submitted.append((fn, args))
        return UnwaitedFuture()


def test_prestart_submits_a_warm_up_per_slot_and_does_not_wait(monkeypatch, tmp_path):
    monkeypatch.setattr(isolation, "ProcessPoolExecutor", RecordingExecutor)
    RecordingExecutor.made.clear()
    concurrency = {"local-search": 2, "ga": 1}
    pool = SolverPool(
        store_root=tmp_path,
        processes=True,
        threads=1,
        niceness=0,
        concurrency=concurrency,
        queue_length=1,
        queue_wait_s=1,
    )
    pool.prestart(["local-search", "ga", "equal-split"], "3")
    assert [executor.size for executor in RecordingExecutor.made] == [2, 1]
    assert [executor.submitted for executor in RecordingExecutor.made] == [
        [(isolation.warm_up_process, ("local-search", "3"))] * 2,
        [(isolation.warm_up_process, ("ga", "3"))],
    ]


@pytest.mark.live  # a solver process
def test_a_default_server_starts_one_solver_process_at_its_solvers_first_request(model_store_copy):
    before = set(multiprocessing.active_children())
    with TestClient(create_app(Settings(model_store=model_store_copy.root, warmup_sizes=[(6, 2)]))) as client:
        wait_ready(client)
        assert set(multiprocessing.active_children()) == before
        response = client.post("/allocate", json=dense_body(5, 2, seed=1, solver="local-search"))
        assert response.status_code == 200 and response.json()["solver"] == "local-search"
        assert len(set(multiprocessing.active_children()) - before) == 1  # one of its two slots


def refine_thread_pool(root) -> SolverPool:
    """A pool of one lognn-refine thread."""
    return SolverPool(
        store_root=root,
        processes=False,
        threads=1,
        niceness=0,
        concurrency={"lognn-refine": 1},
        queue_length=1,
        queue_wait_s=1,
    )


def test_a_solver_thread_prepares_its_solver_before_its_first_request(monkeypatch, tmp_path):
    calls: list[str] = []
    spec = isolation.SOLVERS["lognn-refine"]
    monkeypatch.setitem(isolation.SOLVERS, "lognn-refine", replace(spec, prepare=lambda: calls.append("prepare")))
    pool = refine_thread_pool(tmp_path)
    assert pool._pool("lognn-refine").submit(lambda: calls.append("request")).result(timeout=10) is None
    assert calls == ["prepare", "request"]


def test_a_failing_preparation_leaves_the_pool_answering(monkeypatch, tmp_path, caplog):
    def broken() -> None:
        raise RuntimeError("no kernels")

    spec = isolation.SOLVERS["lognn-refine"]
    monkeypatch.setitem(isolation.SOLVERS, "lognn-refine", replace(spec, prepare=broken))
    pool = refine_thread_pool(tmp_path)
    assert pool._pool("lognn-refine").submit(lambda: 7).result(timeout=10) == 7
    assert "could not prepare solver lognn-refine" in caplog.text


def test_refine_is_prepared_by_loading_its_search_kernels():
    assert isolation.SOLVERS["lognn-refine"].prepare is refine_module.load_search_kernels
    refine_module.load_search_kernels()  # runs the compiled search on its tiny cell
