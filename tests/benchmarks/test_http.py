import pytest

from benchmarks import servers
from benchmarks.cells import dense_cell, request_bytes
from benchmarks.http import answers_per_s


@pytest.mark.live  # the floor server
def test_the_throughput_phase_counts_answers_and_fails_on_an_error_answer():
    with servers.floor() as url:
        assert answers_per_s(url, request_bytes(dense_cell(6, 2), True), clients=2, seconds=0.3) > 0
        with pytest.raises(RuntimeError, match="answered 500"):
            answers_per_s(url, b"{}", clients=2, seconds=0.3)  # the floor has no error handlers: a 500
