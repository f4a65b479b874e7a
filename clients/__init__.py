"""Python client for the LOGNN allocation service, free of the service's heavy dependencies.

Only httpx and pydantic are needed (numpy and matplotlib for the simulated cell: the
``simulate`` extra of the ``lognn-client`` distribution, clients/pyproject.toml): this package
never imports torch.

>>> from clients import LognnClient, AllocateRequest
>>> with LognnClient(base_url="http://127.0.0.1:8000") as client:   # doctest: +SKIP
...     result = client.allocate(AllocateRequest(
...         users=[{"id": "u1", "task_size": 0.42}], servers=[{"id": "s1", "cpu": 0.8}],
...         channel_gains=[[0.31]]))

The names below are imported on first use (module ``__getattr__``), so ``lognn --version`` and
``lognn health`` load neither the pydantic models nor httpx they do not need
(tests/clients/test_import_sets.py).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from clients.client import AsyncLognnClient, LognnClient
    from clients.errors import (
        ApiError,
        Conflict,
        Forbidden,
        InvalidRequest,
        LognnError,
        NotFound,
        NoWriter,
        Overloaded,
        PayloadTooLarge,
        ResponseFormatError,
        ServerError,
        StoreUnwritable,
        Timeout,
        TransportError,
        Unauthorized,
        Unavailable,
        WaitTimeout,
    )
    from clients.models import (
        AllocateRequest,
        AllocateResponse,
        BatchRequest,
        BatchResponse,
        DelaySummary,
        ErrorItem,
        FinetuneAccepted,
        FinetuneRequest,
        Health,
        Job,
        JobProgress,
        JobValidation,
        Link,
        LinkAllocation,
        ModelList,
        ModelVersion,
        Params,
        Server,
        User,
        UserDelay,
        WarmStart,
    )

_HOMES = {
    "AsyncLognnClient": "client",
    "LognnClient": "client",
    "ApiError": "errors",
    "Conflict": "errors",
    "Forbidden": "errors",
    "InvalidRequest": "errors",
    "LognnError": "errors",
    "NotFound": "errors",
    "NoWriter": "errors",
    "Overloaded": "errors",
    "PayloadTooLarge": "errors",
    "ResponseFormatError": "errors",
    "ServerError": "errors",
    "StoreUnwritable": "errors",
    "Timeout": "errors",
    "TransportError": "errors",
    "Unauthorized": "errors",
    "Unavailable": "errors",
    "WaitTimeout": "errors",
    "AllocateRequest": "models",
    "AllocateResponse": "models",
    "BatchRequest": "models",
    "BatchResponse": "models",
    "DelaySummary": "models",
    "ErrorItem": "models",
    "FinetuneAccepted": "models",
    "FinetuneRequest": "models",
    "Health": "models",
    "Job": "models",
    "JobProgress": "models",
    "JobValidation": "models",
    "Link": "models",
    "LinkAllocation": "models",
    "ModelList": "models",
    "ModelVersion": "models",
    "Params": "models",
    "Server": "models",
    "User": "models",
    "UserDelay": "models",
    "WarmStart": "models",
}

__all__ = [
    "AllocateRequest",
    "AllocateResponse",
    "ApiError",
    "AsyncLognnClient",
    "BatchRequest",
    "BatchResponse",
    "Conflict",
    "DelaySummary",
    "ErrorItem",
    "FinetuneAccepted",
    "FinetuneRequest",
    "Forbidden",
    "Health",
    "InvalidRequest",
    "Job",
    "JobProgress",
    "JobValidation",
    "Link",
    "LinkAllocation",
    "LognnClient",
    "LognnError",
    "ModelList",
    "ModelVersion",
    "NoWriter",
    "NotFound",
    "Overloaded",
    "Params",
    "PayloadTooLarge",
    "ResponseFormatError",
    "Server",
    "ServerError",
    "StoreUnwritable",
    "Timeout",
    "TransportError",
    "Unauthorized",
    "Unavailable",
    "User",
    "UserDelay",
    "WaitTimeout",
    "WarmStart",
]


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"clients.{_HOMES[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
