"""The API fixtures (make_client) for the in-process replica tests."""

from tests.service.api.conftest import make_client  # noqa: F401
