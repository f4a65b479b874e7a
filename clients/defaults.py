"""The client's defaults, in a module of their own so that the ``lognn`` commands can build
their parsers without importing httpx or the pydantic models (standard library only)."""

DEFAULT_BASE_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT_S = 30.0
