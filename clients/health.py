"""The answers' base model and the health answer, apart from :mod:`clients.models`, so that
``lognn health`` builds one pydantic model rather than importing every one of them
(tests/clients/test_import_sets.py); :mod:`clients.models` and :mod:`clients` export both."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class _Response(BaseModel):
    model_config = ConfigDict(extra="ignore", protected_namespaces=(), defer_build=True)


class Health(_Response):
    """``GET /healthz`` or ``GET /readyz``; ``ok`` and ``status_code`` come from the HTTP answer."""

    ok: bool
    status_code: int
    status: str = ""
    model_version: str | None = None
    detail: str | None = None
