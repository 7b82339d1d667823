"""What a live session runs, as the registry keeps it (`LiveSettings`), and the
one function that turns it into a `sim.engine.Case`: `build_live_case`. Building a case is work
of a client's choosing (a trajectory, a table), so it runs in worker threads, never on the
tick or the event loop; the tick only swaps the finished case into its slot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from app.options import RunOptions
from kb.compiled import KnowledgeBase, content_hash
from sim.engine import Case
from sim.params import ParameterError
from sim.scenarios import build_case
from sim.target import BUILTIN, ScenarioError, TargetSpec, hold, is_named, resolve


class BadSetting(ValueError):
    """A setting the live side cannot run: 'field: reason' lines (422, or `status`)."""

    def __init__(self, problems: list[str], status: int = 422) -> None:
        self.problems = problems
        self.status = status
        super().__init__("; ".join(problems))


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
    elif is_named(opts.scenario):
        target = resolve(opts.scenario, opts.seed)
    else:
        raise BadSetting(
            [
                f"scenario: {opts.scenario!r} is not one of {', '.join(BUILTIN)} or "
                "family:NAME; a CSV "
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
    except ParameterError as exc:  # names the run option (sim.params)
        raise BadSetting([str(exc)]) from None
    except ScenarioError as exc:
        raise BadSetting([f"scenario: {exc}"]) from None
    return case


__all__ = ["BadSetting", "KnowledgeBase", "LiveSettings", "build_live_case", "content_hash"]
