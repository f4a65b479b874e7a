"""The versioned model store (docs/OPERATIONS.md, "The model store"). The shipped versions live beside this file."""

from pathlib import Path

from model_store.store import CorruptVersion, LoadedVersion, ModelStore, NoGoodVersion, StoreError, UnknownVersion

DEFAULT_ROOT = Path(__file__).resolve().parent

__all__ = [
    "DEFAULT_ROOT",
    "CorruptVersion",
    "LoadedVersion",
    "ModelStore",
    "NoGoodVersion",
    "StoreError",
    "UnknownVersion",
]
