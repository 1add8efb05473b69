"""Background jobs that build scenario graphs, with status and progress."""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

from forethought.errors import ForethoughtError
from forethought.server.errors import UnknownJobError
from forethought_client.wire import BuildJob

log = logging.getLogger(__name__)

JobStatus = Literal["queued", "running", "succeeded", "failed"]
JobEvent = Callable[[str], None]
"""Metrics hook: called with the status a job reaches (running, succeeded, failed)."""

_HISTORY = 1000


@dataclass
class JobProgress:
    """What a running job reports; the job's function updates it."""

    id: str
    scenario: str
    created: float
    status: JobStatus = "queued"
    phase: str = "queued"
    progress: float = 0.0
    nodes: int = 0
    message: str | None = None
    finished: float | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def update(
        self, phase: str, progress: float, nodes: int | None = None, message: str | None = None
    ) -> None:
        with self._lock:
            self.phase = phase
            self.progress = min(1.0, max(self.progress, progress))
            if nodes is not None:
                self.nodes = nodes
            if message is not None:
                self.message = message

    def snapshot(self) -> BuildJob:
        with self._lock:
            return BuildJob(
                id=self.id,
                scenario=self.scenario,
                status=self.status,
                phase=self.phase,
                progress=self.progress,
                nodes=self.nodes,
                message=self.message,
                created=self.created,
                finished=self.finished,
            )


class BuildJobs:
    """A small pool that runs build jobs one at a time per worker and remembers the last 1,000."""

    def __init__(self, workers: int, on_event: JobEvent | None = None) -> None:
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="forethought-build")
        self._jobs: OrderedDict[str, JobProgress] = OrderedDict()
        self._lock = threading.Lock()
        self._on_event = on_event or (lambda status: None)

    def submit(self, scenario: str, work: Callable[[JobProgress], None]) -> tuple[JobProgress, Future[None]]:
        job = JobProgress(id=uuid.uuid4().hex, scenario=scenario, created=time.time())
        with self._lock:
            self._jobs[job.id] = job
            while len(self._jobs) > _HISTORY:
                self._jobs.popitem(last=False)
        return job, self._pool.submit(self._run, job, work)

    def _run(self, job: JobProgress, work: Callable[[JobProgress], None]) -> None:
        with job._lock:
            job.status = "running"
        self._on_event("running")
        try:
            work(job)
        except ForethoughtError as exc:
            self._finish(job, "failed", str(exc))
            log.error("build of scenario %r failed: %s", job.scenario, exc)
        except Exception as exc:  # a bug: the job fails, the service keeps serving
            self._finish(job, "failed", f"unexpected error: {type(exc).__name__}: {exc}")
            log.exception("build of scenario %r failed unexpectedly", job.scenario)
        else:
            self._finish(job, "succeeded", None)

    def _finish(self, job: JobProgress, status: JobStatus, message: str | None) -> None:
        with job._lock:
            job.status = status
            job.finished = time.time()
            if status == "succeeded":
                job.progress = 1.0
                job.phase = "ready"
            if message is not None:
                job.message = message
        self._on_event(status)

    def get(self, job_id: str) -> BuildJob:
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise UnknownJobError(f"no build job {job_id!r}")
        return job.snapshot()

    def all(self) -> list[BuildJob]:
        with self._lock:
            jobs = list(self._jobs.values())
        return [j.snapshot() for j in jobs]

    def shutdown(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
