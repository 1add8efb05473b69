"""Admin registrations shared by every replica: one file per scenario in ``registrations_dir``.

The folder is the truth; an announcement over zenoh is only a nudge to look at it now. Every
replica that names the same folder (a shared volume) serves the same admin registrations:

* an admin ``POST`` or ``DELETE`` on one replica is applied there, then written here (atomically:
  a temporary file, ``fsync``, ``os.replace``), then announced (:class:`Announcement`);
* every replica reads the folder at start-up (after its configured scenarios), again on each
  announcement of another replica, and every ``registrations_rescan_seconds`` (a lost
  announcement, or a replica without zenoh, still converges);
* a file is applied with the admin API's own checks (the spec's schema, its world, artifact paths
  inside the artifact roots); a file that does not decode or whose digest does not match is
  logged once and skipped, and nothing of it is registered.

A file, ``<scenario>.json``::

    {"format": 1, "scenario": "mine", "revision": 3, "state": "registered",
     "spec": {... the ScenarioSpec ...}, "spec_digest": "<sha256 of the canonical spec>"}

A removal writes a *tombstone* (``"state": "removed"``, ``"spec": null``) rather than deleting
the file: a replica started later applies it after its configuration, so a removed configured
scenario stays removed there too, as it is on the replicas that were running; and a name's
revision keeps counting through removals, so every write of a name (a re-registration of the
same spec after a removal included) is a new file with a new digest that no replica mistakes for
one it has already applied. Two replicas writing the same name at once: the last ``os.replace``
wins and every replica converges on it. Deleting a file by hand forgets the registration (a
replica drops the admin scenario it had from it). The digests detect corruption and stray edits,
not an attacker who can write the folder: the folder is as trusted as the scenario files (what
it can name is still confined to the artifact roots).

This module imports neither FastAPI nor zenoh: the adapters hand it announcements and take its
own to send (:meth:`SharedRegistrations.announce_with`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import queue
import re
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from forethought.errors import ArtifactFormatError, ArtifactIntegrityError, ConfigurationError
from forethought.server.errors import UnknownScenarioError
from forethought.server.registry import ScenarioRegistry
from forethought_client.wire import SCENARIO_NAME_PATTERN, BuildJob, ScenarioSpec

log = logging.getLogger(__name__)

FORMAT = 1
"""The version of the file layout above."""

_NAME = re.compile(SCENARIO_NAME_PATTERN)
_SUFFIX = ".json"
_DIGEST = re.compile(r"^[0-9a-f]{64}$")


def spec_digest(spec: ScenarioSpec) -> str:
    """sha256 of the spec's canonical JSON (sorted keys, no spaces): equal specs, equal digests."""
    canonical = json.dumps(spec.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def file_digest(data: bytes) -> str:
    """sha256 of a registration file's bytes: what an announcement names."""
    return hashlib.sha256(data).hexdigest()


@dataclass(frozen=True)
class Registration:
    """One scenario's file: a registered spec, or a tombstone (``spec`` None)."""

    scenario: str
    revision: int
    spec: ScenarioSpec | None
    digest: str
    """sha256 of the file's bytes."""

    @property
    def removed(self) -> bool:
        return self.spec is None


def encode(scenario: str, revision: int, spec: ScenarioSpec | None) -> bytes:
    """A registration file's bytes (``spec`` None: a tombstone)."""
    record = {
        "format": FORMAT,
        "scenario": scenario,
        "revision": revision,
        "state": "removed" if spec is None else "registered",
        "spec": None if spec is None else spec.model_dump(mode="json"),
        "spec_digest": None if spec is None else spec_digest(spec),
    }
    return (json.dumps(record, indent=2, sort_keys=True) + "\n").encode()


def decode(scenario: str, data: bytes) -> Registration:
    """The registration in a file's bytes, checked.

    Raises:
        ArtifactFormatError: not JSON, not this layout, another scenario's file, or a spec that is
            not a valid ScenarioSpec.
        ArtifactIntegrityError: the spec does not match its recorded digest (edited or corrupted).
    """
    try:
        record = json.loads(data)
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        raise ArtifactFormatError(f"registration {scenario!r}: not JSON ({exc})") from exc
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        got = record.get("format") if isinstance(record, dict) else type(record).__name__
        raise ArtifactFormatError(f"registration {scenario!r}: expected format {FORMAT}, got {got!r}")
    if record.get("scenario") != scenario:
        raise ArtifactFormatError(
            f"registration {scenario!r}: the file names scenario {record.get('scenario')!r}"
        )
    revision, state = record.get("revision"), record.get("state")
    if not isinstance(revision, int) or isinstance(revision, bool) or revision < 1:
        raise ArtifactFormatError(f"registration {scenario!r}: expected a revision >= 1, got {revision!r}")
    if state == "removed":
        if record.get("spec") is not None:
            raise ArtifactFormatError(f"registration {scenario!r}: a tombstone with a spec")
        return Registration(scenario, revision, None, file_digest(data))
    if state != "registered":
        raise ArtifactFormatError(
            f"registration {scenario!r}: expected state 'registered' or 'removed', got {state!r}"
        )
    try:
        spec = ScenarioSpec.model_validate(record.get("spec"))
    except ValidationError as exc:
        raise ArtifactFormatError(
            f"registration {scenario!r}: not a valid scenario spec ({exc.error_count()} errors)"
        ) from exc
    if spec.name != scenario:
        raise ArtifactFormatError(f"registration {scenario!r}: the spec is named {spec.name!r}")
    recorded = record.get("spec_digest")
    if not isinstance(recorded, str) or recorded != spec_digest(spec):
        raise ArtifactIntegrityError(
            f"registration {scenario!r}: the spec does not match its digest (edited or corrupted)"
        )
    return Registration(scenario, revision, spec, file_digest(data))


class RegistrationStore:
    """The folder of registration files (created if missing).

    Args:
        folder: the shared folder (``registrations_dir``).

    Raises:
        ConfigurationError: the folder cannot be created, or is not a folder.
    """

    def __init__(self, folder: Path) -> None:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigurationError(f"registrations_dir: cannot create {folder} ({exc})") from exc
        self.folder = folder

    def path(self, scenario: str) -> Path:
        if not _NAME.match(scenario):  # the name becomes a file name: never a path
            raise ValueError(f"scenario: expected a name matching {SCENARIO_NAME_PATTERN}, got {scenario!r}")
        return self.folder / f"{scenario}{_SUFFIX}"

    def names(self) -> list[str]:
        """The scenarios with a file (registered or removed); temporary and other files ignored."""
        try:
            entries = os.listdir(self.folder)
        except OSError as exc:
            log.warning("registrations: cannot list %s (%s)", self.folder, exc)
            return []
        stems = (e[: -len(_SUFFIX)] for e in entries if e.endswith(_SUFFIX))
        return sorted(s for s in stems if _NAME.match(s))

    def read_bytes(self, scenario: str) -> bytes | None:
        """The file's bytes (None: no file).

        Raises:
            ArtifactFormatError: something that cannot be read in its place (a folder, no access).
        """
        try:
            return self.path(scenario).read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise ArtifactFormatError(f"registration {scenario!r}: unreadable ({exc.strerror})") from exc

    def write(self, spec: ScenarioSpec) -> Registration:
        """Store ``spec`` as its scenario's registration (the next revision)."""
        return self._write(spec.name, spec)

    def remove(self, scenario: str) -> Registration:
        """Store a tombstone for ``scenario`` (the next revision)."""
        return self._write(scenario, None)

    def _next_revision(self, scenario: str) -> int:
        try:
            data = self.read_bytes(scenario)
            return 1 if data is None else decode(scenario, data).revision + 1
        except (ArtifactFormatError, ArtifactIntegrityError):  # a bad file is overwritten
            return 1

    def _write(self, scenario: str, spec: ScenarioSpec | None) -> Registration:
        target = self.path(scenario)
        data = encode(scenario, self._next_revision(scenario), spec)
        fd, temporary = tempfile.mkstemp(prefix=f".{scenario}.", suffix=".tmp", dir=self.folder)
        try:
            with os.fdopen(fd, "wb") as out:
                out.write(data)
                out.flush()
                os.fsync(out.fileno())
            os.replace(temporary, target)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise
        _fsync_folder(self.folder)  # the rename itself survives a crash
        return decode(scenario, data)


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems cannot sync a folder; the file itself is synced
        pass
    finally:
        os.close(fd)


@dataclass(frozen=True)
class Announcement:
    """What a replica says after it stored a registration or a removal: a nudge, not the truth."""

    replica: str
    scenario: str
    digest: str
    """sha256 of the file it wrote."""

    def to_bytes(self) -> bytes:
        return json.dumps(
            {"replica": self.replica, "scenario": self.scenario, "digest": self.digest}
        ).encode()

    @classmethod
    def from_bytes(cls, data: bytes) -> Announcement:
        """Raises ValueError if ``data`` is not an announcement (a scenario name, a sha256)."""
        record = json.loads(data)
        if not isinstance(record, dict):
            raise ValueError(f"expected a JSON object, got {type(record).__name__}")
        replica, scenario, digest = record.get("replica"), record.get("scenario"), record.get("digest")
        if not isinstance(replica, str) or not isinstance(scenario, str) or not _NAME.match(scenario):
            raise ValueError(f"expected a replica id and a scenario name, got {replica!r}, {scenario!r}")
        if not isinstance(digest, str) or not _DIGEST.match(digest):
            raise ValueError(f"expected a sha256 digest, got {digest!r}")
        return cls(replica, scenario, digest)


_UNSYNCED = ""
"""A name's applied digest when memory may differ from the folder: the next look re-applies it."""
_UNREADABLE = "unreadable"
"""A name's applied digest while its file cannot be read (a folder in its place, no access)."""


class SharedRegistrations:
    """Keeps a registry's admin registrations and the shared folder in step.

    Admin operations go through :meth:`register` and :meth:`remove` (applied, stored, announced);
    the folder is read by :meth:`start`, on :meth:`nudge`, and every ``rescan_seconds``.

    Args:
        registry: this replica's scenarios.
        store: the shared folder.
        replica_id: this replica's id (its own announcements are ignored).
        rescan_seconds: the period of the full rescan.
    """

    def __init__(
        self, registry: ScenarioRegistry, store: RegistrationStore, replica_id: str, rescan_seconds: float
    ) -> None:
        self.registry = registry
        self.store = store
        self.replica_id = replica_id
        self.rescan_seconds = rescan_seconds
        self._applied: dict[str, str] = {}  # scenario -> digest of the file last applied (or refused)
        self._lock = threading.Lock()
        self._announcers: list[Callable[[bytes], None]] = []
        self._nudges: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- life cycle ----------------------------------------------------------------------------------
    def start(self) -> None:
        """Apply the folder now (call after the registry's configured scenarios), then keep
        following it on a thread of its own."""
        self.rescan()
        self._thread = threading.Thread(target=self._follow, name="forethought-registrations", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._nudges.put(None)
        if self._thread is not None:
            self._thread.join(timeout=10)

    def announce_with(self, send: Callable[[bytes], None] | None) -> None:
        """Send each announcement of this replica with ``send`` (None: stop sending)."""
        with self._lock:
            self._announcers = [] if send is None else [send]

    def nudge(self, data: bytes) -> None:
        """Another replica's announcement (quick: the folder is read on this object's thread)."""
        try:
            announcement = Announcement.from_bytes(data)
        except ValueError as exc:
            log.debug("registrations: ignored an announcement that is not one (%s)", exc)
            return
        if announcement.replica == self.replica_id:
            return
        if self._applied.get(announcement.scenario) != announcement.digest:
            self._nudges.put(announcement.scenario)

    # -- admin operations ----------------------------------------------------------------------------
    def register(self, spec: ScenarioSpec, replace: bool = False) -> BuildJob:
        """:meth:`ScenarioRegistry.register`, then stored and announced.

        The folder's state of the name is applied first, so a name registered on another replica
        is taken here too (``ScenarioExistsError`` without ``replace``).
        """
        with self._lock:
            self._sync(spec.name)
            job = self.registry.register(spec, replace)
            stored = self._store(spec.name, lambda: self.store.write(spec))
        self._announce(stored)
        return job

    def remove(self, scenario: str) -> None:
        """:meth:`ScenarioRegistry.remove`, then a tombstone stored and announced."""
        with self._lock:
            self._sync(scenario)
            self.registry.remove(scenario)
            stored = self._store(scenario, lambda: self.store.remove(scenario))
        self._announce(stored)

    def _store(self, scenario: str, write: Callable[[], Registration]) -> Registration:
        try:
            stored = write()
        except OSError:
            # Memory is ahead of the folder now; the next look puts it back in step with the folder.
            self._applied[scenario] = _UNSYNCED
            log.exception("registrations: could not store %r in %s", scenario, self.store.folder)
            raise
        self._applied[scenario] = stored.digest
        state = "removal" if stored.removed else "registration"
        log.info("registrations: stored the %s of %r (revision %d)", state, scenario, stored.revision)
        return stored

    def _announce(self, stored: Registration) -> None:
        message = Announcement(self.replica_id, stored.scenario, stored.digest).to_bytes()
        for send in list(self._announcers):
            try:
                send(message)
            except Exception as exc:  # a lost nudge: the others' rescans still converge
                log.warning("registrations: could not announce %r (%s)", stored.scenario, exc)

    # -- following the folder ------------------------------------------------------------------------
    def rescan(self) -> None:
        """Apply every file that changed since it was last applied, and drop what was deleted."""
        with self._lock:
            for scenario in sorted(set(self.store.names()) | set(self._applied)):
                self._sync(scenario)

    def _follow(self) -> None:
        next_scan = time.monotonic() + self.rescan_seconds
        while not self._stop.is_set():
            try:
                scenario = self._nudges.get(timeout=max(next_scan - time.monotonic(), 0.0))
            except queue.Empty:
                scenario = None
            if self._stop.is_set():
                return
            try:
                if scenario is not None:
                    with self._lock:
                        self._sync(scenario)
                if time.monotonic() >= next_scan:
                    self.rescan()
                    next_scan = time.monotonic() + self.rescan_seconds
            except Exception:  # this thread outlives any one bad file or registry error
                log.exception("registrations: following %s failed; trying again", self.store.folder)

    def _sync(self, scenario: str) -> None:
        """Bring this replica's ``scenario`` in step with its file (the caller holds the lock)."""
        try:
            data = self.store.read_bytes(scenario)
        except ArtifactFormatError as exc:
            if self._applied.get(scenario) != _UNREADABLE:  # logged once, not on every rescan
                self._applied[scenario] = _UNREADABLE
                self._refuse(scenario, "unreadable", exc)
            return
        if data is None:
            if scenario in self._applied:
                del self._applied[scenario]
                self._forget(scenario)
            return
        digest = file_digest(data)
        if self._applied.get(scenario) == digest:
            return
        self._applied[scenario] = digest  # applied or refused: either way, once per file content
        try:
            self._apply(decode(scenario, data))
        except Exception as exc:  # a bad or tampered file is skipped, never half-registered
            self._refuse(scenario, digest[:12], exc)

    def _refuse(self, scenario: str, what: str, exc: Exception) -> None:
        log.warning(
            "registrations: skipped %s (%s): %s: %s",
            self.store.path(scenario),
            what,
            type(exc).__name__,
            exc,
        )

    def _apply(self, registration: Registration) -> None:
        name = registration.scenario
        try:
            entry = self.registry.entry(name)
        except UnknownScenarioError:
            entry = None
        if registration.spec is None:
            if entry is not None:
                self.registry.remove(name)
                log.info("registrations: %r removed (revision %d)", name, registration.revision)
            return
        spec = registration.spec
        if entry is not None and entry.status != "failed" and spec_digest(entry.spec) == spec_digest(spec):
            return  # the same spec again: nothing to rebuild
        job = self.registry.register(spec, replace=True)
        log.info("registrations: %r registered (revision %d, job %s)", name, registration.revision, job.id)

    def _forget(self, scenario: str) -> None:
        """The file is gone: drop the admin scenario this replica had from it."""
        try:
            entry = self.registry.entry(scenario)
        except UnknownScenarioError:
            return
        if entry.origin == "admin":
            try:
                self.registry.remove(scenario)
            except UnknownScenarioError:
                return
            log.info("registrations: %r removed (its file was deleted)", scenario)


def open_shared_registrations(registry: ScenarioRegistry) -> SharedRegistrations | None:
    """The registry's shared registrations, started (None: no ``registrations_dir`` is set).

    Call after :meth:`ScenarioRegistry.start`: the folder's registrations apply over the
    configured scenarios.

    Raises:
        ConfigurationError: the folder cannot be created.
    """
    settings = registry.settings
    if settings.registrations_dir is None:
        return None
    store = RegistrationStore(settings.registrations_dir)
    shared = SharedRegistrations(registry, store, settings.replica_id, settings.registrations_rescan_seconds)
    shared.start()
    log.info("registrations: following %s (rescan every %g s)", store.folder, shared.rescan_seconds)
    return shared


__all__ = [
    "FORMAT",
    "Announcement",
    "Registration",
    "RegistrationStore",
    "SharedRegistrations",
    "decode",
    "encode",
    "file_digest",
    "open_shared_registrations",
    "spec_digest",
]
