"""The :class:`ModelHolder`: which model answers, from loading and warm-up to activation.

The model loads in the app's lifespan, in the background, so the server answers from its first
second: until the model is loaded and warmed up, ``/readyz`` says 503 and model solvers fall
back to the classical one. Every process then follows the store's active pointer
(:meth:`ModelHolder.follow_pointer`, every ``watch_interval_s``): a version activated elsewhere
is loaded and warmed up on the watcher thread while the old one keeps answering, then swapped
in as a whole. A request may pin another version, loaded once and kept in a bounded cache.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import torch

from model_store import ModelStore, StoreError
from service.core.data import paper_scenario
from service.core.evaluation import check
from service.core.model import LOGNN
from service.infra.metrics import Metrics
from service.infra.settings import Settings
from service.solvers import SOLVERS, SolveRequest

log = logging.getLogger(__name__)

WARMUP_ROUNDS = 2


@dataclass(frozen=True)
class Serving:
    """The model answering /allocate; replaced as a whole on activation."""

    version: str
    model: LOGNN
    manifest: dict


class UnknownModelVersion(LookupError):
    """A pinned model version that the store has no good version of."""


def resolve_device(setting: str) -> torch.device:
    if setting == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if setting == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("LOGNN_DEVICE=cuda but torch sees no CUDA device")
    return torch.device(setting)


def _as_lognn(version: str, model: torch.nn.Module) -> LOGNN:
    if not isinstance(model, LOGNN):
        raise TypeError(f"model version {version} is a {type(model).__name__}, not a LOGNN")
    return model


class ModelHolder:
    """The serving model, its readiness, the pointer watcher and the pinned versions."""

    def __init__(self, settings: Settings, store: ModelStore, metrics: Metrics) -> None:
        self.settings = settings
        self.store = store
        self.metrics = metrics
        self.device = resolve_device(settings.device)
        self.serving: Serving | None = None
        self.ready = False
        self.not_ready_reason = "the model is loading"
        # The pointer this process last followed (or chose not to: a version that fails to load).
        self._followed_pointer: str | None = None
        self._watch_stop = threading.Event()
        self._watch_now = threading.Event()
        self._watcher: threading.Thread | None = None
        self._activation = threading.Lock()
        self._pinned: OrderedDict[str, Serving] = OrderedDict()
        self._pinned_lock = threading.Lock()

    @property
    def model_version(self) -> str | None:
        serving = self.serving
        return serving.version if serving else None

    def load_and_warm_up(self, after_ready: Callable[[str], None], fallback_solver: str) -> None:
        """Load the active version (or the newest good one), run it on several sizes, become
        ready, call ``after_ready(version)`` and start following the active pointer. Readiness
        waits only for what a ``lognn`` request needs: the model, loaded and warmed up.
        Without a usable version, ``fallback_solver`` answers meanwhile (the log says so)."""
        self._followed_pointer = self.store.active_version()
        try:
            loaded = self.store.active()
        except StoreError as error:
            self.not_ready_reason = f"no usable model: {error}"
            log.error("no model to serve (%s); /allocate answers with %s", error, fallback_solver)
            self.start_watching()
            return
        model = _as_lognn(loaded.version, loaded.model)
        self._serve(loaded.version, model, loaded.manifest)
        self.not_ready_reason = "the model is warming up"
        started = time.perf_counter()
        self._warm_up(model)
        self._become_ready()
        log.info(
            "model version %s loaded and warmed up in %.2f s",
            loaded.version,
            time.perf_counter() - started,
            extra={"model_version": loaded.version},
        )
        after_ready(loaded.version)
        self.start_watching()

    def start_watching(self) -> None:
        if self._watcher is None and not self._watch_stop.is_set():
            self._watcher = threading.Thread(target=self._watch, name="pointer-watcher", daemon=True)
            self._watcher.start()

    def follow_soon(self) -> None:
        """Look at the active pointer now rather than at the next interval."""
        self._watch_now.set()

    def _watch(self) -> None:
        torch.set_num_threads(self.settings.torch_threads)
        while not self._watch_stop.is_set():
            self._watch_now.wait(self.settings.watch_interval_s)
            self._watch_now.clear()
            if self._watch_stop.is_set():
                return
            try:
                self.follow_pointer()
            except Exception:  # a bad version must not stop the watching
                log.exception("following the active pointer failed")

    def follow_pointer(self) -> bool:
        """Serve the version the active pointer names, if it changed since last followed: load
        and warm it up here while the old one answers, then swap. Returns whether it swapped."""
        pointer = self.store.active_version()
        if pointer is None or pointer == self._followed_pointer:
            return False
        self._followed_pointer = pointer  # a version that fails to load is not retried every poll
        if pointer == self.model_version:
            return False
        try:
            loaded = self.store.load(pointer)
        except StoreError as error:
            log.error(
                "the active pointer names model version %s, which is refused (%s); still serving %s",
                pointer,
                error,
                self.model_version,
            )
            return False
        started = time.perf_counter()
        model = _as_lognn(pointer, loaded.model)
        self._warm_up(model)
        with self._activation:
            if self.store.active_version() != pointer:
                return False  # moved on while this one loaded: the next poll follows
            self._serve(loaded.version, model, loaded.manifest)
            self._become_ready()
        log.info(
            "followed the active pointer to model version %s (loaded and warmed up in %.2f s)",
            pointer,
            time.perf_counter() - started,
            extra={"model_version": pointer},
        )
        return True

    def _become_ready(self) -> None:
        if not self.ready:
            self.ready = True
            self.metrics.ready.set(1)

    def _warm_up(self, model: LOGNN) -> None:
        generator = torch.Generator().manual_seed(0)
        lognn = SOLVERS["lognn"]
        for users, servers in self.settings.warmup_sizes:
            request = SolveRequest(paper_scenario(users, servers, generator))
            for _ in range(WARMUP_ROUNDS):
                # The answer's exact check too: its kernels compile (or load from numba's
                # cache) here, before readiness, not on the first request.
                check(request.scenario, lognn.solve(request, model).allocation)

    def _serve(self, version: str, model: LOGNN, manifest: dict) -> None:
        self.serving = Serving(version, model.to(self.device).eval(), manifest)
        self.metrics.set_active(version, manifest)

    def activate(self, version: str) -> Serving:
        """Load ``version``, point the store at it and serve it (raises StoreError)."""
        # One activation at a time, so the store's pointer and the served model agree.
        with self._activation:
            loaded = self.store.load(version)
            model = _as_lognn(version, loaded.model)
            self.store.activate(version)
            self._followed_pointer = version
            self._serve(loaded.version, model, loaded.manifest)
            if not self.ready:
                self._warm_up(model)
                self._become_ready()
            serving = self.serving
        log.info("serving model version %s", version, extra={"model_version": version})
        assert serving is not None
        return serving

    def activate_candidate(self, version: str, base_version: str) -> str | None:
        """A fine-tune's published candidate activated, unless the serving version changed
        from the job's base meanwhile: then the note that says why it was not."""
        if self.model_version != base_version:
            note = (
                f"published as version {version} but not activated: the serving version changed from "
                f"{base_version} to {self.model_version} while the job ran"
            )
            log.warning(note)
            return note
        self.activate(version)
        return None

    def serving_for(self, version: str | None) -> Serving | None:
        """The model that answers: the serving one, or a pinned version (loaded once, kept in a
        bounded cache); None while no model is ready. Raises :class:`UnknownModelVersion`."""
        serving = self.serving if self.ready else None
        if version is None or (serving is not None and serving.version == version):
            return serving
        with self._pinned_lock:
            cached = self._pinned.get(version)
            if cached is not None:
                self._pinned.move_to_end(version)
                return cached
        try:
            loaded = self.store.load(version)
        except StoreError as error:
            raise UnknownModelVersion(f"the store has no good model version {version!r}: {error}") from None
        if not isinstance(loaded.model, LOGNN):
            raise UnknownModelVersion(f"model version {version!r} is not a LOGNN")
        pinned = Serving(loaded.version, loaded.model.to(self.device).eval(), loaded.manifest)
        with self._pinned_lock:
            self._pinned[version] = pinned
            while len(self._pinned) > self.settings.pinned_models:
                self._pinned.popitem(last=False)
        return pinned

    def shutdown(self) -> None:
        self._watch_stop.set()
        self._watch_now.set()
        if self._watcher is not None:
            self._watcher.join(30)
