"""Versioned model checkpoints on disk: atomic publishing, sha256 checks, an active pointer.

Layout under ``root``::

    ACTIVE                      the active version id, one line (replaced atomically)
    versions/<v>/weights.pt     torch.save({"config": ..., "state_dict": ...})
    versions/<v>/manifest.json  config, sha256 of weights.pt, parent, training data, metrics

A version is built in ``versions/.tmp-<pid>-*`` (weights first, manifest last) and renamed
into place, so a reader sees either no version or a whole one. A version is *good* when it
loads: its manifest is readable, its weights match the manifest's sha256, load with
``weights_only=True`` (no unpickling), hold finite tensors, carry the manifest's config and
rebuild through the injected builder (the state dict matches the config's architecture).
Any other version is refused; :meth:`ModelStore.active` then falls back to the newest good
version and says so in the log. Version ids are decimal integers of at most
:data:`MAX_VERSION_DIGITS` digits; any other name is unknown. Temporaries left by an
interrupted write (staging directories and atomic-write files of processes that are gone)
are removed by :meth:`ModelStore.clean_temporaries`, which the service runs at start-up.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

from model_store.files import atomic_write, write_durably

if TYPE_CHECKING:  # torch is imported where weights are read or written: listing a store needs none
    import torch

log = logging.getLogger(__name__)

WEIGHTS_FILE = "weights.pt"
MANIFEST_FILE = "manifest.json"
ACTIVE_FILE = "ACTIVE"
MANIFEST_FORMAT = 1
# Version ids are 1 to 18 ASCII digits (an int64 holds them); any other name is unknown.
MAX_VERSION_DIGITS = 18
_VERSION_ID = re.compile(rf"[0-9]{{1,{MAX_VERSION_DIGITS}}}")
STAGING_PREFIX = ".tmp-"
# Fault injection for the crash tests (tests/service/cluster/test_crash.py): with this variable
# naming a file, a publish writes its staging path there once the staging directory is whole,
# just before the rename, and waits, so a test can kill the writer between staging and rename.
HOLD_BEFORE_RENAME_ENV = "LOGNN_TEST_HOLD_BEFORE_RENAME"
# A temporary's name carries its writer's pid: .tmp-<pid>-* (staging), .<file>.<pid>.*.tmp (atomic writes).
_STAGING_PID = re.compile(rf"{re.escape(STAGING_PREFIX)}(\d+)-")
_ATOMIC_PID = re.compile(r"\..+?\.(?:(\d+)\.)?[^.]+\.tmp")  # the pid is absent in older ones


class StoreError(Exception):
    """Base of every model store error."""


class UnknownVersion(StoreError, LookupError):
    """The version does not exist in the store."""


class CorruptVersion(StoreError):
    """The version exists but is partial, fails its sha256 check or does not rebuild."""


class NoGoodVersion(StoreError):
    """The store holds no loadable version at all."""


class _Unloadable(Exception):
    """Why checked weights do not rebuild into a model (wrapped into :class:`CorruptVersion`)."""


@dataclass(frozen=True)
class LoadedVersion:
    version: str
    model: torch.nn.Module
    manifest: dict


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


# Rebuilds a model from a checkpoint's config and state dict, raising on any mismatch; the
# store knows nothing of the model's class, the caller passes this in.
ModelBuilder = Callable[[dict, dict], "torch.nn.Module"]


class ModelStore:
    """Reads and writes the versions under ``root``; safe to share between threads."""

    def __init__(self, root: Path, build: ModelBuilder) -> None:
        self.root = Path(root)
        self.build = build
        self.versions_dir = self.root / "versions"
        self._lock = threading.Lock()
        # Why the weights of a sha256 (and config) do not rebuild, or None when they do: a
        # version's files never change under its id, so listing rebuilds each one once.
        self._rebuild_errors: dict[tuple[str, str], str | None] = {}

    # -- reading -------------------------------------------------------------------------

    def version_ids(self) -> list[str]:
        """Every version directory's id, oldest first (good or not)."""
        if not self.versions_dir.is_dir():
            return []
        ids = [p.name for p in self.versions_dir.iterdir() if _VERSION_ID.fullmatch(p.name) and p.is_dir()]
        return sorted(ids, key=int)

    def manifest(self, version: str) -> dict:
        """The version's manifest after checking its weights against the recorded sha256."""
        directory = self._directory(version)
        try:
            manifest = json.loads((directory / MANIFEST_FILE).read_text())
        except FileNotFoundError:
            raise CorruptVersion(f"model version {version} is partial: {MANIFEST_FILE} is missing") from None
        except (OSError, ValueError) as error:
            raise CorruptVersion(f"model version {version} has an unreadable manifest: {error}") from None
        if not isinstance(manifest, dict) or "sha256" not in manifest or "config" not in manifest:
            raise CorruptVersion(f"model version {version} has a manifest without sha256 or config")
        weights = directory / WEIGHTS_FILE
        if not weights.is_file():
            raise CorruptVersion(f"model version {version} is partial: {WEIGHTS_FILE} is missing")
        actual = sha256_of(weights)
        if actual != manifest["sha256"]:
            raise CorruptVersion(
                f"model version {version} is corrupt: {WEIGHTS_FILE} has sha256 "
                f"{actual[:12]}..., manifest says {str(manifest['sha256'])[:12]}..."
            )
        return manifest

    def load(self, version: str) -> LoadedVersion:
        """Rebuild the version's model on the CPU, in eval mode; raises :class:`CorruptVersion`."""
        manifest = self.manifest(version)
        try:
            model = self._rebuild(version, manifest)
        except _Unloadable as error:
            raise CorruptVersion(f"model version {version} does not rebuild: {error}") from None
        model.eval()
        return LoadedVersion(version, model, manifest)

    def _rebuild(self, version: str, manifest: dict) -> torch.nn.Module:
        """The version's model, from weights whose sha256 has been checked; raises :class:`_Unloadable`."""
        import torch

        try:
            checkpoint = torch.load(self._directory(version) / WEIGHTS_FILE, map_location="cpu", weights_only=True)
            config, state_dict = checkpoint["config"], checkpoint["state_dict"]
            if config != manifest["config"]:
                raise _Unloadable("its weights' config differs from its manifest's")
            broken = [
                name
                for name, tensor in state_dict.items()
                if not isinstance(tensor, torch.Tensor) or (tensor.is_floating_point() and not tensor.isfinite().all())
            ]
            if broken:
                raise _Unloadable(f"tensors that are not finite tensors: {', '.join(broken[:3])}")
            return self.build(config, state_dict)
        except _Unloadable:
            raise
        except Exception as error:  # any failure to rebuild means the version is unusable
            raise _Unloadable(str(error).splitlines()[0] if str(error) else type(error).__name__) from None

    def _rebuild_error(self, version: str, manifest: dict) -> str | None:
        """Why the version does not rebuild, or None; cached by its weights' sha256 and config."""
        key = (str(manifest["sha256"]), json.dumps(manifest["config"], sort_keys=True, default=str))
        if key not in self._rebuild_errors:
            try:
                self._rebuild(version, manifest)
            except _Unloadable as error:
                self._rebuild_errors[key] = str(error)
            else:
                self._rebuild_errors[key] = None
        return self._rebuild_errors[key]

    def active_version(self) -> str | None:
        """The id the active pointer names, or None when there is no pointer or it names no
        version id (an unreadable or garbled ACTIVE file)."""
        pointer = self._pointer_text()
        return pointer if pointer is not None and _VERSION_ID.fullmatch(pointer) else None

    def _pointer_text(self) -> str | None:
        try:
            raw = (self.root / ACTIVE_FILE).read_bytes()
        except FileNotFoundError:
            return None
        except OSError as error:
            return f"<unreadable: {error.strerror}>"
        return raw.decode("ascii", errors="replace").strip() or None

    def active(self) -> LoadedVersion:
        """The active version, or else the newest good version, logging why it fell back."""
        pointer = self.active_version()
        text = self._pointer_text()
        if pointer is None and text is not None:
            shown = text if len(text) <= 40 else f"{text[:37]}..."
            log.error("the active pointer %r names no version id; falling back to the newest good version", shown)
        if pointer is not None:
            try:
                return self.load(pointer)
            except StoreError as error:
                log.error(
                    "active model version %s refused (%s); falling back to the newest good version", pointer, error
                )
        for version in reversed(self.version_ids()):
            if version == pointer:
                continue
            try:
                loaded = self.load(version)
            except CorruptVersion as error:
                log.error("model version %s refused: %s", version, error)
                continue
            log.warning("serving model version %s (active pointer: %s)", version, pointer)
            return loaded
        raise NoGoodVersion(f"no loadable model version under {self.versions_dir}")

    def versions(self) -> list[dict]:
        """Every version, oldest first: its manifest, lineage, whether it is good (it loads:
        checked once per weights' sha256) and active."""
        pointer = self.active_version()
        manifests: dict[str, dict] = {}
        entries = []
        for version in self.version_ids():
            entry: dict = {"version": version, "active": version == pointer}
            try:
                manifest = self.manifest(version)
            except CorruptVersion as error:
                entry.update(good=False, error=str(error))
                entries.append(entry)
                continue
            reason = self._rebuild_error(version, manifest)
            if reason is not None:
                entry.update(good=False, error=f"model version {version} does not rebuild: {reason}")
            else:
                manifests[version] = manifest
                entry.update(manifest, good=True, error=None)
                entry["version"] = version
            entries.append(entry)
        for entry in entries:
            entry["lineage"] = self._lineage(entry["version"], manifests)
        return entries

    # -- writing -------------------------------------------------------------------------

    def publish(
        self,
        config: dict,
        state_dict: dict,
        *,
        parent: str | None,
        training_data: dict,
        metrics: dict,
        activate: bool = True,
    ) -> str:
        """Write a model (its ``config`` and ``state_dict``) as a new version, with the id one above
        the highest, and return that id."""
        self.versions_dir.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}-", dir=self.versions_dir))
        staging.chmod(0o755)  # mkdtemp makes it private; a version is as readable as its store
        try:
            import torch

            weights = staging / WEIGHTS_FILE
            state = {name: tensor.detach().cpu().clone() for name, tensor in state_dict.items()}
            torch.save({"config": config, "state_dict": state}, weights)
            manifest = {
                "format": MANIFEST_FORMAT,
                "config": config,
                "sha256": sha256_of(weights),
                "weights_bytes": weights.stat().st_size,
                "parent": parent,
                "training_data": training_data,
                "metrics": metrics,
                "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
            }
            with self._lock:
                version = self._rename_into_place(staging, manifest)
                if activate:
                    self._write_pointer(version)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        log.info("published model version %s (parent %s)%s", version, parent, ", activated" if activate else "")
        return version

    def activate(self, version: str) -> None:
        """Point the store at ``version`` after checking that it loads."""
        self.load(version)
        with self._lock:
            self._write_pointer(version)
        log.info("activated model version %s", version)

    def clean_temporaries(self) -> list[Path]:
        """Remove the staging directories and atomic-write temporaries that interrupted writes
        left, keeping those of processes still alive (they may be writing now); returns what
        was removed."""
        candidates: list[tuple[Path, int | None]] = []
        if self.versions_dir.is_dir():
            for path in self.versions_dir.iterdir():
                if path.name.startswith(STAGING_PREFIX):
                    match = _STAGING_PID.match(path.name)
                    candidates.append((path, int(match.group(1)) if match else None))
        if self.root.is_dir():
            for path in self.root.iterdir():
                match = _ATOMIC_PID.fullmatch(path.name)
                if match and path.is_file():
                    candidates.append((path, int(match.group(1)) if match.group(1) else None))
        removed = []
        for path, pid in candidates:
            if pid is not None and pid != os.getpid() and _alive(pid):
                continue
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed.append(path)
            log.warning("removed %s, left by an interrupted write", path)
        return removed

    # -- internals -----------------------------------------------------------------------

    def _directory(self, version: str) -> Path:
        version = str(version)
        if not _VERSION_ID.fullmatch(version):
            shown = repr(version) if len(version) <= 40 else f"{version[:37]!r}... ({len(version)} characters)"
            raise UnknownVersion(f"unknown model version {shown}: version ids are 1 to {MAX_VERSION_DIGITS} digits")
        if not (self.versions_dir / version).is_dir():
            raise UnknownVersion(f"unknown model version {version!r}")
        return self.versions_dir / version

    def _rename_into_place(self, staging: Path, manifest: dict) -> str:
        # Another process may claim the same id first; rename then fails and we take the next.
        while True:
            ids = self.version_ids()
            version = str(int(ids[-1]) + 1 if ids else 1)
            manifest["version"] = version
            write_durably(staging / MANIFEST_FILE, json.dumps(manifest, indent=2, sort_keys=True).encode())
            _hold_before_rename(staging)
            try:
                os.rename(staging, self.versions_dir / version)
            except OSError:
                if (self.versions_dir / version).exists():
                    continue
                raise
            return version

    def _write_pointer(self, version: str) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        atomic_write(self.root / ACTIVE_FILE, f"{version}\n".encode())

    @staticmethod
    def _lineage(version: str, manifests: dict[str, dict]) -> list[str]:
        """``version`` and its ancestors, newest first, as far as good manifests reach."""
        chain = [version]
        parent = manifests.get(version, {}).get("parent")
        while parent is not None and parent not in chain:
            chain.append(str(parent))
            parent = manifests.get(str(parent), {}).get("parent")
        return chain


def _hold_before_rename(staging: Path) -> None:
    marker = os.environ.get(HOLD_BEFORE_RENAME_ENV)
    if marker:
        Path(marker).write_text(str(staging))
        time.sleep(3600)


def _alive(pid: int) -> bool:
    """Whether a process with this id exists (one of another user counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
