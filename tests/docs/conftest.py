from tests.service.api.conftest import client, make_client  # noqa: F401  (the in-process app fixtures)
