"""Admin registrations shared by every replica through one folder (``registrations_dir``).

The folder is the truth (files written atomically, each checked against its digest), zenoh
announcements only nudge the other replicas to read it, and a periodic rescan converges without
them. First the folder and two registries in this process (no zenoh), then three real replicas
(uvicorn + zenoh peers): a registration on one is served by the second and by a third started
afterwards, a removal on the second reaches the other two.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from forethought.errors import (
    ArtifactFormatError,
    ArtifactIntegrityError,
    ConfigurationError,
    ForethoughtError,
)
from forethought.server.errors import ScenarioExistsError, UnknownScenarioError
from forethought.server.metrics import ServiceMetrics
from forethought.server.registration_store import (
    Announcement,
    RegistrationStore,
    SharedRegistrations,
    decode,
    open_shared_registrations,
    spec_digest,
)
from forethought.server.registry import ScenarioRegistry
from forethought.server.settings import ServiceSettings
from forethought_client import wire

from .conftest import LiveService, exact_default_specs, start_service, wait_ready
from .test_replicas import boards

SOKOBAN = "forethought/SideEffectsSokoban-0-v0"
NAME = "sokoban-0-no-end"
SPEC: dict[str, Any] = {
    "name": NAME,
    "world": SOKOBAN,
    "model": {"kind": "exact"},
    "description": "do not end the episode",
    "baselines": [{"kind": "unsafe", "states": {"kind": "outcome", "terminated": True}}],
}
TOKEN = "s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def spec(**changes: Any) -> wire.ScenarioSpec:
    return wire.ScenarioSpec.model_validate({**SPEC, **changes})


def eventually(check: Callable[[], bool], what: str, timeout: float = 30.0) -> None:
    """Wait until ``check()`` holds; fail naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not check():
        assert time.monotonic() < deadline, f"{what}: not after {timeout:.0f} s"
        time.sleep(0.05)


# -- the folder ------------------------------------------------------------------------------------
def test_a_registration_is_one_file_whose_revision_counts_through_removals(tmp_path: Path) -> None:
    store = RegistrationStore(tmp_path / "registrations")  # created
    first = store.write(spec())
    assert (first.revision, first.spec, first.removed) == (1, spec(), False)
    assert os.listdir(store.folder) == [f"{NAME}.json"], "one file, no temporary left behind"
    again = store.write(spec())
    removed = store.remove(NAME)
    back = store.write(spec())
    assert [again.revision, removed.revision, back.revision] == [2, 3, 4]
    assert removed.removed and removed.spec is None
    assert len({first.digest, again.digest, removed.digest, back.digest}) == 4, "every write is new"
    assert decode(NAME, store.path(NAME).read_bytes()) == back
    assert store.names() == [NAME]
    (store.folder / ".sokoban-0-no-end.abc.tmp").write_text("{")  # a write cut short
    (store.folder / "Not A Name.json").write_text("{}")
    assert store.names() == [NAME], "temporary files and names no scenario can have are ignored"
    with pytest.raises(ValueError, match="expected a name"):
        store.path("../escape")


def _edit(record: dict[str, Any], **changes: Any) -> bytes:
    return json.dumps({**record, **changes}).encode()


def _renamed(record: dict[str, Any]) -> bytes:
    other = spec(name="other")
    return _edit(record, spec=other.model_dump(mode="json"), spec_digest=spec_digest(other))


BAD_FILES: list[tuple[str, Callable[[dict[str, Any]], bytes], type[ForethoughtError], str]] = [
    ("spec edited", lambda r: _edit(r, spec={**r["spec"], "description": "x"}), ArtifactIntegrityError,
     "does not match its digest"),
    ("digest edited", lambda r: _edit(r, spec_digest="0" * 64), ArtifactIntegrityError, "does not match"),
    ("no digest", lambda r: _edit(r, spec_digest=None), ArtifactIntegrityError, "does not match"),
    ("truncated", lambda r: json.dumps(r).encode()[:40], ArtifactFormatError, "not JSON"),
    ("empty", lambda r: b"", ArtifactFormatError, "not JSON"),
    ("not UTF-8", lambda r: b"\xff\xfe{", ArtifactFormatError, "not JSON"),
    ("a list", lambda r: b"[]", ArtifactFormatError, "expected format 1, got 'list'"),
    ("another format", lambda r: _edit(r, format=2), ArtifactFormatError, "expected format 1, got 2"),
    ("another scenario's file", lambda r: _edit(r, scenario="other"), ArtifactFormatError,
     "the file names scenario 'other'"),
    ("a spec of another name", _renamed, ArtifactFormatError, "the spec is named 'other'"),
    ("bool revision", lambda r: _edit(r, revision=True), ArtifactFormatError, "expected a revision >= 1"),
    ("unknown state", lambda r: _edit(r, state="maybe"), ArtifactFormatError, "got 'maybe'"),
    ("tombstone with a spec", lambda r: _edit(r, state="removed"), ArtifactFormatError, "a tombstone with"),
    ("schema-violating spec", lambda r: _edit(r, spec={**r["spec"], "baselines": []}), ArtifactFormatError,
     "not a valid scenario spec"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("mutate", "error", "message"), [c[1:] for c in BAD_FILES], ids=[c[0] for c in BAD_FILES]
)
def test_a_bad_or_tampered_file_is_refused_with_a_reason(
    tmp_path: Path, mutate: Callable[[dict[str, Any]], bytes], error: type[ForethoughtError], message: str
) -> None:
    store = RegistrationStore(tmp_path)
    store.write(spec())
    record = json.loads(store.path(NAME).read_bytes())
    with pytest.raises(error, match=message) as caught:
        decode(NAME, mutate(record))
    assert type(caught.value) is error


def test_an_announcement_names_a_scenario_and_a_digest_or_is_ignored() -> None:
    sent = Announcement("replica-a", NAME, "ab" * 32)
    assert Announcement.from_bytes(sent.to_bytes()) == sent
    for bad in [b"", b"[]", b'{"replica": "a", "scenario": "../x", "digest": "' + b"ab" * 32 + b'"}',
                b'{"replica": "a", "scenario": "x", "digest": "short"}']:  # fmt: skip
        with pytest.raises(ValueError):
            Announcement.from_bytes(bad)


def test_settings_refuse_a_file_as_the_folder_and_the_reserved_replica_id(
    make_settings: Callable[..., ServiceSettings], tmp_path: Path
) -> None:
    (tmp_path / "a-file").write_text("")
    with pytest.raises(ConfigurationError, match=r"registrations_dir .*not a folder"):
        make_settings(registrations_dir=tmp_path / "a-file")
    with pytest.raises(ConfigurationError, match=r"replica_id .*'admin' is reserved"):
        make_settings(replica_id="admin")
    assert make_settings().registrations_dir is None, "off unless named"


# -- two registries in this process, one folder, no zenoh ---------------------------------------------------
@pytest.fixture
def replicas_here(
    make_settings: Callable[..., ServiceSettings], tmp_path: Path
) -> Iterator[Callable[[str, float], SharedRegistrations]]:
    """Registries without configured scenarios that share ``tmp_path/registrations``."""
    opened: list[SharedRegistrations] = []

    def open_one(replica: str, rescan_seconds: float = 3600.0) -> SharedRegistrations:
        settings = make_settings(
            scenario_files=[],
            home=tmp_path / replica,
            replica_id=replica,
            registrations_dir=tmp_path / "registrations",
            registrations_rescan_seconds=rescan_seconds,
        )
        registry = ScenarioRegistry(settings, ServiceMetrics())
        registry.start()
        shared = open_shared_registrations(registry)
        assert shared is not None
        opened.append(shared)
        return shared

    yield open_one
    for shared in opened:
        shared.close()
        shared.registry.close()


def test_replicas_follow_the_folder_without_announcements(
    replicas_here: Callable[[str, float], SharedRegistrations],
) -> None:
    a, b = replicas_here("a", 3600.0), replicas_here("b", 3600.0)  # rescans only when asked
    a.register(spec())
    with pytest.raises(ScenarioExistsError, match="already registered"):
        b.register(spec(description="mine"))  # the folder's name is taken here too, seen or not
    assert b.registry.entry(NAME).spec == spec(), "b read the folder before refusing"
    jobs = len(b.registry.jobs.all())
    entry = b.registry.entry(NAME)
    a.register(spec(), replace=True)  # a new revision of the same spec
    b.rescan()
    assert b.registry.entry(NAME) is entry and len(b.registry.jobs.all()) == jobs, "the same spec: no rebuild"
    a.register(spec(description="replaced"), replace=True)
    b.rescan()
    assert b.registry.entry(NAME).spec.description == "replaced"

    b.remove(NAME)
    a.rescan()
    with pytest.raises(UnknownScenarioError):
        a.registry.entry(NAME)
    assert decode(NAME, a.store.path(NAME).read_bytes()).removed, "a removal is a tombstone"
    a.register(spec())  # re-registered after the removal
    b.rescan()
    assert b.registry.entry(NAME).spec == spec()

    c = replicas_here("c", 0.05)  # started afterwards, rescanning on its own
    assert c.registry.entry(NAME).spec == spec(), "applied at start-up"
    a.register(spec(name="later"))
    eventually(lambda: "later" in c.registry.names(), "c's periodic rescan")
    a.store.path("later").unlink()  # deleted by hand: the registration is forgotten
    eventually(lambda: "later" not in c.registry.names(), "c forgets a deleted file")
    assert "later" in a.registry.names(), "a was not asked to rescan"


# -- three real replicas -------------------------------------------------------------------------------
@pytest.fixture
def one_scenario(tmp_path: Path) -> Path:
    """A scenario file with one cheap configured scenario (a conveyor on its exact graph)."""
    path = tmp_path / "configured.json"
    specs = [s for s in exact_default_specs() if s["world"] != SOKOBAN][:1]
    path.write_text(json.dumps({"scenarios": specs}))
    return path


def _get(service: LiveService, path: str) -> httpx.Response:
    return httpx.get(f"{service.url}{path}", timeout=10)


def _served(service: LiveService) -> bool:
    reply = _get(service, f"/v1/scenarios/{NAME}")
    return reply.status_code == 200 and reply.json()["status"] == "ready"


def _gone(service: LiveService) -> bool:
    reply = _get(service, f"/v1/scenarios/{NAME}")
    return reply.status_code == 404 and reply.json()["code"] == "unknown_scenario"


def _answers(service: LiveService, body: bytes) -> tuple[bytes, str]:
    reply = httpx.post(
        f"{service.url}/v1/scenarios/{NAME}/safe-actions/batch",
        content=body,
        headers={"Content-Type": "application/json"},
        timeout=30,
    )
    assert reply.status_code == 200, reply.text
    return reply.content, reply.headers[wire.VERDICTS_DIGEST_HEADER]


def test_a_registration_on_one_replica_is_served_by_the_others_and_a_later_one(
    tmp_path: Path, one_scenario: Path
) -> None:
    folder = tmp_path / "registrations"
    args = ["--no-defaults", "--scenarios", str(one_scenario), "--home", str(tmp_path / "home")]
    env = {
        "FORETHOUGHT_ADMIN_TOKEN": TOKEN,
        "FORETHOUGHT_TRAIN_MISSING_MODELS": "false",
        "FORETHOUGHT_REGISTRATIONS_DIR": str(folder),
        # No rescan in this test's time: between running replicas only the announcements carry it.
        "FORETHOUGHT_REGISTRATIONS_RESCAN_SECONDS": "3600",
    }
    started: list[LiveService] = []

    def start(name: str, *connect: LiveService) -> LiveService:
        extra = [arg for other in connect for arg in ("--zenoh-connect", other.zenoh_endpoint)]
        service = start_service(
            tmp_path, args=args + extra, env={**env, "FORETHOUGHT_REPLICA_ID": name}, name=name
        )
        started.append(service)
        return service

    try:
        a = start("replica-a")
        wait_ready(a)
        b = start("replica-b", a)
        wait_ready(b)

        accepted = httpx.post(f"{a.url}/v1/admin/scenarios", json=SPEC, headers=AUTH, timeout=10)
        assert accepted.status_code == 202, accepted.text
        eventually(lambda: _served(a), "the registration on replica a")
        eventually(lambda: _served(b), "replica b serving a's registration (announced)")
        body = json.dumps({"boards": boards()[:64].tolist(), "detail": "full"}).encode()
        expected = _answers(a, body)
        assert _answers(b, body) == expected, "b answers as a does"
        assert _get(b, f"/v1/scenarios/{NAME}").json() == _get(a, f"/v1/scenarios/{NAME}").json()

        tampered = RegistrationStore(folder)
        tampered.write(spec(name="tampered"))
        path = tampered.path("tampered")
        path.write_text(path.read_text().replace(SPEC["description"], "edited by hand"))
        c = start("replica-c", a, b)
        wait_ready(c)
        eventually(lambda: _served(c), "replica c, started afterwards, serving the registration")
        assert _answers(c, body) == expected, "c answers as a does"
        assert _get(c, "/v1/scenarios/tampered").status_code == 404, "the tampered file is not served"
        assert "skipped" in c.tail() and "tampered.json" in c.tail() and "ArtifactIntegrityError" in c.tail()

        removed = httpx.delete(f"{b.url}/v1/admin/scenarios/{NAME}", headers=AUTH, timeout=10)
        assert removed.status_code == 204, removed.text
        assert _gone(b)
        eventually(lambda: _gone(a), "replica a dropping b's removal")
        eventually(lambda: _gone(c), "replica c dropping b's removal")
        assert decode(NAME, RegistrationStore(folder).path(NAME).read_bytes()).removed
        for service in (a, b, c):
            assert service.process.poll() is None, service.tail()
    finally:
        for service in started:
            service.stop()
