"""The node's control step and its safety rules, without ROS (tested on a fake clock).

`Tracker` is one slot of an engine `Pool`: before each step its robot is put at the measured
UGV pose (`Pool.set_pose`) and its UAV held at the measured UAV position; the slot is advanced
one control period with its record, and the record's commands are the command. So the node
runs the engine's own compiled rule table, matching, smoothing and PID step; the simulated
vehicle's own motion over the period is discarded (the next measured pose replaces it).

Two ways to decide when to step, both ending in a `Step`:
- `Supervisor` (timer mode): a step per control period with the latest poses; a pose missing,
  older than stale_after_s or not finite gives a zero Twist at that period.
- `Lockstep` (deterministic mode): a step per UGV pose received, with the UAV position at the
  UGV pose's stamp (the sample of that stamp, or the linear interpolation of the two around
  it); a UGV pose waits until a UAV pose at or after its stamp has arrived, at most
  stale_after_s of stamps. Fed the poses of a simulation, it gives its trace's commands.

After a zero Twist the controller starts over (its integrals and derivative filters cleared,
as at start), so a pose that comes back does not meet the state of an old one.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from app.ros2.frames import twist_of_command
from sim import layout as L
from sim.engine import Case, NoiseParams, Pool
from sim.expert import RuleTable
from sim.scenarios import RunSpec, build_case
from sim.target import MAX_ABS_COORD_M, hold

MAX_UAV_SAMPLES = 4096
"""UAV poses kept for the deterministic mode's interpolation (older ones are dropped)."""
MAX_PENDING = 4096
"""UGV poses waiting for the UAV's in the deterministic mode (the oldest goes first)."""


@dataclass(frozen=True)
class PoseSample:
    """A measured pose: position [m] and heading [rad] in the lab's frame, the message's
    stamp [ns] and when it arrived [s, the node's clock]."""

    x: float
    y: float
    yaw: float = 0.0
    z: float = 0.0
    stamp_ns: int = 0
    received_s: float = 0.0

    @property
    def finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.x, self.y, self.yaw, self.z))


@dataclass(frozen=True)
class Step:
    """One control period: the Twist to publish and what the state reports. faults is empty
    when the controller ran; else it says why the Twist is zero."""

    linear_m_s: float
    angular_rad_s: float
    u_linear: float = 0.0
    u_angular: float = 0.0
    rule: int = -1
    rule_name: str = ""
    faults: tuple[str, ...] = ()
    stamp_ns: int = 0
    row: np.ndarray | None = field(default=None, repr=False)
    ugv: PoseSample | None = None
    uav: PoseSample | None = None

    @property
    def tracking(self) -> bool:
        return not self.faults


def node_case(spec: RunSpec, table: RuleTable) -> Case:
    """The case of the node's slot: the spec's controller, vehicle and formation offset, a
    held UAV, no simulated noise or latency (the real ones are the robot's), no end."""
    case = build_case(replace(spec, noise=NoiseParams(), duration_s=None), table, hold(0.0, 0.0))
    return replace(case, duration_s=math.inf)


class Tracker:
    """The expert PID of one UGV: the engine's step on measured poses (see the module)."""

    def __init__(self, spec: RunSpec, table: RuleTable, kb_label: str = "") -> None:
        case = node_case(spec, table)
        self.pool = Pool(capacity=1, dt_s=case.dt_s, parallel=False)
        self.slot = self.pool.add(case)
        self.vehicle = case.vehicle
        self.rule_names = table.rule_names
        self.kb_label = kb_label
        self.offset_m = case.formation_offset_m
        # The compiled step loads from numba's cache at its first call (a second or so):
        # taken here, not at the robot's first control period.
        self.step(PoseSample(0.0, 0.0), PoseSample(1.0, 0.0))
        self.pool.reset(self.slot)

    @property
    def dt_s(self) -> float:
        return self.pool.dt_s

    def set_table(self, table: RuleTable, kb_label: str) -> None:
        """Another rule table from the next step on, with the engine's bumpless rule (the
        controller's state carries on; time smoothing joins the new gains' output)."""
        self.pool.set_table(self.slot, table)
        self.rule_names = table.rule_names
        self.kb_label = kb_label

    def step(self, ugv: PoseSample, uav: PoseSample, stamp_ns: int = 0) -> Step:
        """One control period on these poses (both finite, within +-1e4 m)."""
        self.pool.set_pose(self.slot, ugv.x, ugv.y, ugv.yaw)
        self.pool.set_target_position(self.slot, uav.x, uav.y)
        rec = self.pool.advance(1, record=True)
        assert rec is not None
        row = rec[self.slot, 0].copy()
        u_l, u_a = float(row[L.R_UL]), float(row[L.R_UA])
        v, w = twist_of_command(u_l, u_a, self.vehicle)
        rule = int(row[L.R_RULE])
        return Step(v, w, u_l, u_a, rule, self.rule_names[rule], (), stamp_ns, row, ugv, uav)

    def halt(self, faults: tuple[str, ...], stamp_ns: int = 0, ugv: PoseSample | None = None,
             uav: PoseSample | None = None) -> Step:  # fmt: skip
        """A zero Twist; the controller starts over at the next step."""
        self.pool.reset(self.slot)
        return Step(0.0, 0.0, faults=faults, stamp_ns=stamp_ns, ugv=ugv, uav=uav)


def pose_faults(name: str, pose: PoseSample | None) -> list[str]:
    if pose is None:
        return [f"{name}: no pose received yet"]
    if not pose.finite:
        return [f"{name}: pose is not finite"]
    if max(abs(pose.x), abs(pose.y)) > MAX_ABS_COORD_M:
        return [f"{name}: position beyond +-{MAX_ABS_COORD_M:g} m"]
    return []


class Supervisor:
    """Timer mode: `tick(now)` once per control period with the latest poses."""

    def __init__(self, tracker: Tracker, stale_after_s: float) -> None:
        self.tracker = tracker
        self.stale_after_s = stale_after_s
        self.ugv: PoseSample | None = None
        self.uav: PoseSample | None = None

    def faults(self, now_s: float) -> tuple[str, ...]:
        out: list[str] = []
        for name, pose in (("ugv", self.ugv), ("uav", self.uav)):
            bad = pose_faults(name, pose)
            if not bad and pose is not None and now_s - pose.received_s > self.stale_after_s:
                bad = [f"{name}: pose is {now_s - pose.received_s:.3f} s old "
                       f"(stale after {self.stale_after_s:g} s)"]  # fmt: skip
            out += bad
        return tuple(out)

    def tick(self, now_s: float, stamp_ns: int = 0) -> Step:
        faults = self.faults(now_s)
        if faults:
            return self.tracker.halt(faults, stamp_ns, self.ugv, self.uav)
        assert self.ugv is not None and self.uav is not None
        return self.tracker.step(self.ugv, self.uav, stamp_ns)


class Lockstep:
    """Deterministic mode: a step per UGV pose, at the UAV position of its stamp."""

    def __init__(self, tracker: Tracker, stale_after_s: float) -> None:
        self.tracker = tracker
        self.stale_ns = round(stale_after_s * 1e9)
        self._uav_t: list[int] = []
        self._uav: list[PoseSample] = []
        self.pending: deque[PoseSample] = deque()

    def on_uav(self, pose: PoseSample) -> list[Step]:
        i = bisect.bisect_right(self._uav_t, pose.stamp_ns)
        if i > 0 and self._uav_t[i - 1] == pose.stamp_ns:
            self._uav[i - 1] = pose  # the same stamp again: the newer message
        else:
            self._uav_t.insert(i, pose.stamp_ns)
            self._uav.insert(i, pose)
        if len(self._uav) > MAX_UAV_SAMPLES:
            del self._uav_t[0], self._uav[0]
        return self._release()

    def on_ugv(self, pose: PoseSample) -> list[Step]:
        self.pending.append(pose)
        return self._release()

    def _release(self) -> list[Step]:
        out = []
        while self.pending:
            first = self.pending[0]
            newest_uav = self._uav_t[-1] if self._uav_t else None
            ready = newest_uav is not None and newest_uav >= first.stamp_ns
            waited_out = self.pending[-1].stamp_ns - first.stamp_ns > self.stale_ns
            if not (ready or waited_out or len(self.pending) > MAX_PENDING):
                break
            self.pending.popleft()
            out.append(self._step(first))
        return out

    def uav_at(self, stamp_ns: int) -> tuple[PoseSample | None, str | None]:
        """The UAV at a stamp: its sample there, or the interpolation of the two around it;
        (None, why) when there is none within stale_after_s."""
        ts = self._uav_t
        i = bisect.bisect_left(ts, stamp_ns)
        if i < len(ts) and ts[i] == stamp_ns:
            return self._uav[i], None
        if i == 0:
            return None, "uav: no pose at or before the UGV pose's stamp"
        lo = self._uav[i - 1]
        if i == len(ts):
            if stamp_ns - ts[i - 1] > self.stale_ns:
                return None, (f"uav: the last pose is {(stamp_ns - ts[i - 1]) * 1e-9:.3f} s "
                              "older than the UGV pose")  # fmt: skip
            return lo, None
        hi = self._uav[i]
        if ts[i] - ts[i - 1] > self.stale_ns:
            return None, "uav: no pose within stale_after_s of the UGV pose's stamp"
        f = (stamp_ns - ts[i - 1]) / (ts[i] - ts[i - 1])
        return PoseSample(lo.x + f * (hi.x - lo.x), lo.y + f * (hi.y - lo.y), 0.0,
                          lo.z + f * (hi.z - lo.z), stamp_ns, hi.received_s), None  # fmt: skip

    def _step(self, ugv: PoseSample) -> Step:
        faults = pose_faults("ugv", ugv)
        uav, why = self.uav_at(ugv.stamp_ns)
        if why is not None:
            faults.append(why)
        else:
            faults += pose_faults("uav", uav)
        if faults:
            return self.tracker.halt(tuple(faults), ugv.stamp_ns, ugv, uav)
        assert uav is not None
        return self.tracker.step(ugv, uav, ugv.stamp_ns)
