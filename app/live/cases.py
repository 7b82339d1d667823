"""What a live session runs, as the registry keeps it (`LiveSettings`, `KnowledgeBase`), and the
one function that turns it into a `sim.engine.Case`: `build_live_case`. Building a case is work
of a client's choosing (a trajectory, a table), so it runs in worker threads, never on the
tick or the event loop; the tick only swaps the finished case into its slot.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, replace
from typing import Any

from app.options import RunOptions
from sim.engine import Case
from sim.expert import RuleTable
from sim.scenarios import build_case
from sim.target import BUILTIN, ScenarioError, TargetSpec, hold, resolve

ENGINE_NAMES = (
    ("latency", "latency_s"), ("pose noise", "pose_noise_m"), ("pose_std", "pose_noise_m"),
    ("yaw", "yaw_noise_deg"), ("floor", "floor_noise"), ("measurement_rate", "mocap_rate_hz"),
    ("window", "window_s"), ("distance band", "distance_band_m"), ("angle band", "angle_band_deg"),
    ("band", "distance_band_m"), ("arrival", "arrival_radius_m"), ("start", "start"),
    ("offset", "offset"), ("duration", "duration_s"), ("gain", "pid_gains"),
    ("tolerance", "tolerance_m"), ("steady", "steady_window_s"), ("seed", "seed"),
)  # fmt: skip
"""The option a message of the engine's validation is about (by a word in it)."""


def _option_named_in(message: str) -> str:
    low = message.lower()
    return next((opt for word, opt in ENGINE_NAMES if word in low), "(settings)")


class BadSetting(ValueError):
    """A setting the live side cannot run: 'field: reason' lines (422, or `status`)."""

    def __init__(self, problems: list[str], status: int = 422) -> None:
        self.problems = problems
        self.status = status
        super().__init__("; ".join(problems))


@dataclass(frozen=True)
class KnowledgeBase:
    """A knowledge base as a session runs it: its compiled table and where it came from
    (a stored version, or a draft known by the hash of its content)."""

    table: RuleTable
    name: str
    kb_id: str | None = None
    version: int | None = None
    sha256: str | None = None
    distance_thresholds_m: tuple[float, ...] = ()
    angle_thresholds_deg: tuple[float, ...] = ()

    def provenance(self) -> dict[str, Any]:
        return {"kb_id": self.kb_id, "version": self.version, "sha256": self.sha256,
                "name": self.name}  # fmt: skip


def content_hash(document: dict[str, Any]) -> str:
    """sha256 of a document's canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(document, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class LiveSettings:
    """Everything a session's case is built from. Immutable: a change is a new object."""

    options: RunOptions
    real_time_factor: float
    kb: KnowledgeBase
    uploaded: TargetSpec | None = None  # an uploaded CSV scenario
    held: tuple[float, float] | None = None  # the UAV held by hand at (x, y) [m]

    def to_dict(self) -> dict[str, Any]:
        """The settings as GET /api/sessions/{id} and the "settings" event show them."""
        return {**self.options.model_dump(mode="json"), "real_time_factor": self.real_time_factor,
                "kb_id": self.kb.kb_id, "kb_version": self.kb.version}  # fmt: skip


def build_live_case(settings: LiveSettings, dt_s: float) -> Case:
    """The case a session with these settings runs at the server's control period dt_s [s]
    (runs until paused when no duration is set). Raises BadSetting naming the field."""
    opts = settings.options
    if opts.dt_s != dt_s:
        raise BadSetting([f"dt_s: live sessions run at the server's control period, {dt_s:g} s"])
    uploaded = settings.uploaded
    if uploaded is not None and opts.scenario == uploaded.name:
        target = uploaded
    elif opts.scenario in BUILTIN:
        target = resolve(opts.scenario, opts.seed)
    else:
        raise BadSetting(
            [
                f"scenario: {opts.scenario!r} is not one of {', '.join(BUILTIN)}; a CSV "
                "trajectory is uploaded with PUT /api/sessions/{id}/scenario"
            ]
        )
    if settings.held is not None:
        target = hold(*settings.held, name=target.name)
    try:
        case = build_case(opts.to_run_spec(), settings.kb.table, target)
        if opts.duration_s is None:
            case = replace(case, duration_s=math.inf)
        case.validate()
    except (ValueError, ScenarioError) as exc:
        raise BadSetting([f"{_option_named_in(str(exc))}: {exc}"]) from None
    return case
