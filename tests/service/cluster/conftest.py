"""Fixtures of the cluster tests: the API's make_client, and an untrained second version."""

import pytest
import torch

from tests.conftest import publish_fresh
from tests.service.api.conftest import make_client  # noqa: F401  (the in-process replicas)


@pytest.fixture
def random_second(model_store_copy) -> str:
    """Version 2, a seeded untrained LOGNN (not active): a fine-tune of it improves reliably."""
    torch.manual_seed(1)
    return publish_fresh(model_store_copy, parent=None, training_data={"source": "random"}, metrics={}, activate=False)
