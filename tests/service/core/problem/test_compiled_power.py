"""The compiled power control against its torch reference, :func:`server_power_control`."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from service.core.problem.compiled_power import compiled_server_power_control
from service.core.problem.power import _LOG_FLOOR, server_power_control

from .test_power import groups


@settings(max_examples=60, deadline=None)
@given(groups(), st.sampled_from([0, 1, 10]), st.booleans())
def test_compiled_power_control_matches_the_torch_reference(data, steps, with_initial):
    task, snr, group, count, bandwidth, initial = data
    start = initial if with_initial else None
    fraction, delay = compiled_server_power_control(task, snr, group, count, bandwidth, steps, start, _LOG_FLOOR)
    expected_fraction, expected_delay = server_power_control(task, snr, group, count, bandwidth, steps, start)
    # The same iteration; only the order of the sums differs, so the figures agree to float noise.
    assert delay.tolist() == pytest.approx(expected_delay.tolist(), rel=1e-9)
    assert fraction.tolist() == pytest.approx(expected_fraction.tolist(), rel=1e-6, abs=1e-12)


def test_compiled_power_control_of_no_members_is_empty():
    empty = torch.zeros(0, dtype=torch.float64)
    fraction, delay = compiled_server_power_control(
        empty, empty, torch.zeros(0, dtype=torch.int64), 2, 1.0, 5, None, _LOG_FLOOR
    )
    assert fraction.shape == (0,) and delay.tolist() == [0.0, 0.0]
