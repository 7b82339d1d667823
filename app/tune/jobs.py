"""Tuning jobs of the web app: each runs an acquisition (`app.tune.fair.acquire`) in a worker
thread of its own
(the kernel releases the GIL; the event loop never runs a search), reports its progress
through a snapshot read by polling, and stops at the next generation when cancelled.

At most `max_running` jobs run at once on a server and one per client (by its address);
finished jobs are kept (the last `keep` of them) with their result and report.
"""

from __future__ import annotations

import secrets
import shutil
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.tune.search import Progress, TuneResult

__all__ = ["Busy", "Job", "TuneJobs"]

ACTIVE = ("queued", "running")


class Busy(Exception):
    """No job can start now: `reason` for a person; per_client: this client's job runs."""

    def __init__(self, reason: str, per_client: bool) -> None:
        self.reason = reason
        self.per_client = per_client
        super().__init__(reason)


@dataclass
class Job:
    id: str
    client: str
    budget: int
    state: str = "queued"  # queued, running, done, cancelled, failed
    evaluations: int = 0
    generation: int = 0
    best: float | None = None
    elapsed_s: float = 0.0
    eta_s: float | None = None
    created: float = field(default_factory=time.time)
    result: dict[str, Any] | None = None
    error: str | None = None
    report_dir: Path | None = None
    note: str | None = None  # e.g. "done, not stored: conflict: ..."
    document: Any = None  # the tuned document, once there is a result
    cancel: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None

    def snapshot(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "state": self.state,
            "evaluations": self.evaluations,
            "budget": self.budget,
            "generation": self.generation,
            "best_objective": self.best,
            "elapsed_s": round(self.elapsed_s, 3),
            "eta_s": None if self.eta_s is None else round(self.eta_s, 3),
            "result": self.result,
            "error": self.error,
            "note": self.note,
            "report": self.report_dir is not None and self.state == "done",
        }


Work = Callable[[Job, Callable[[Progress], None]], tuple[TuneResult, dict[str, Any]]]
"""A job's work: the search's result (the one kept) and the job's result (JSON-ready)."""


class TuneJobs:
    def __init__(
        self,
        max_running: int = 1,
        keep: int = 100,
        per_client: int | None = 1,
        new_id: Callable[[], str] = lambda: secrets.token_hex(8),
    ) -> None:
        """per_client: jobs one client may run at once (None: not limited here; the web app
        applies its per-client quota, app.clients); new_id: the job ids (app.replicas)."""
        self.max_running = max_running
        self.keep = keep
        self.per_client = per_client
        self.new_id = new_id
        self._jobs: OrderedDict[str, Job] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, job_id: str) -> Job | None:
        with self._lock:
            return self._jobs.get(job_id)

    def start(self, client: str, budget: int, work: Work, with_report: bool) -> Job:
        """Start `work(job, on_progress)` in a thread, or raise Busy."""
        with self._lock:
            active = [j for j in self._jobs.values() if j.state in ACTIVE]
            mine = [j for j in active if j.client == client]
            if self.per_client is not None and len(mine) >= self.per_client:
                raise Busy(
                    f"one tuning job at a time per client: job {mine[0].id} is {mine[0].state}",
                    True,
                )
            if len(active) >= self.max_running:
                raise Busy(
                    f"the server runs at most {self.max_running} tuning job(s) at once; "
                    "try again when one has finished",
                    False,
                )
            job = Job(self.new_id(), client, budget)
            if with_report:
                job.report_dir = Path(tempfile.mkdtemp(prefix="expertpid-tune-"))
            self._jobs[job.id] = job
            self._evict()
        job.thread = threading.Thread(target=self._run, args=(job, work), daemon=True,
                                      name=f"tune-{job.id}")  # fmt: skip
        job.thread.start()
        return job

    def _run(self, job: Job, work: Work) -> None:
        job.state = "running"

        def on_progress(p: Progress) -> None:
            job.evaluations, job.generation, job.best = p.evaluations, p.generation, p.best
            job.elapsed_s, job.eta_s = p.elapsed_s, p.eta_s

        try:
            result, summary = work(job, on_progress)
            job.result = summary
            job.evaluations, job.best = result.evaluations, result.objective
            job.eta_s = 0.0
            job.state = "cancelled" if job.cancel.is_set() else "done"
        except Exception as exc:  # the job fails, the server goes on
            job.error = f"{type(exc).__name__}: {exc}"
            job.state = "failed"

    def cancel(self, job_id: str) -> Job | None:
        job = self.get(job_id)
        if job is not None and job.state in ACTIVE:
            job.cancel.set()
        return job

    def _evict(self) -> None:
        done = [j for j in self._jobs.values() if j.state not in ACTIVE]
        for j in done[: max(0, len(self._jobs) - self.keep)]:
            del self._jobs[j.id]
            if j.report_dir is not None:
                shutil.rmtree(j.report_dir, ignore_errors=True)

    def shutdown(self, timeout_s: float = 10.0) -> None:
        """Cancel every job, wait for their threads, remove their reports."""
        with self._lock:
            jobs = list(self._jobs.values())
        for j in jobs:
            j.cancel.set()
        for j in jobs:
            if j.thread is not None:
                j.thread.join(timeout_s)
            if j.report_dir is not None:
                shutil.rmtree(j.report_dir, ignore_errors=True)
