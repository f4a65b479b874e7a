"""Fixtures shared by the core tests."""

import pytest
import torch

from service.core.model import LOGNN


@pytest.fixture(scope="module")
def model() -> LOGNN:
    torch.manual_seed(0)
    return LOGNN().eval()
