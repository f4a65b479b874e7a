"""Python client for the LOGNN allocation service, free of the service's heavy dependencies.

Only httpx and pydantic are needed (numpy and matplotlib for the simulated cell: the
``simulate`` extra of the ``lognn-client`` distribution, clients/pyproject.toml): this package
never imports torch.

>>> from clients import LognnClient, AllocateRequest
>>> with LognnClient(base_url="http://127.0.0.1:8000") as client:   # doctest: +SKIP
...     result = client.allocate(AllocateRequest(
...         users=[{"id": "u1", "task_size": 0.42}], servers=[{"id": "s1", "cpu": 0.8}],
...         channel_gains=[[0.31]]))
"""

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
