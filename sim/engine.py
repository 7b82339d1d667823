"""Runs. A `Case` says what to simulate; a `Pool` holds robots in slots and steps them all
through the one kernel (`sim.kernel`); `Batch` is a pool filled with cases that run to their
own ends; `simulate` is a batch of one with its trace; `evaluate_gains` runs K gain tables over
a set of cases in one kernel call and returns a metrics array (tuning).

A pool's slots come and go, pause, reset and change rule table or target between two steps
without touching the other slots' state. Every robot has its own clock, so its target, noise
streams, measurement sampling and steady-state window follow its own time. Memory is O(N) for
N robots: the kernel keeps the metrics online, and records are returned only when asked for.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sim import fuzzy, pursuit
from sim import layout as L
from sim import params as P
from sim.controllers import ControllerSpec
from sim.expert import RuleTable, wrap_angle
from sim.kernel import CHUNK_ROBOTS, World, advance_parallel, advance_serial, plan
from sim.metrics import METRIC_COLUMNS, MetricParams, Metrics, finalize, finalize_array
from sim.metrics import initial as initial_metrics
from sim.target import MAX_ABS_COORD_M, TGT_HOLD, TGT_TABLE, TargetSpec, hold
from sim.vehicle import VehicleParams

DEFAULT_DT_S: float = P.DT.default  # 50 Hz control period
PARALLEL_FROM_ROBOT_STEPS = 500
"""The parallel build hands chunks of CHUNK_ROBOTS robots to the cores: it gains only from two
chunks on, and below this many robot-steps per call (robots x periods) its few microseconds of
dispatch cost more than the second core gives (measured on 2 cores: 100 robots x 1 step 27 us
serial, 29 us parallel; x 10 steps 201 vs 117 us; 1000 x 1: 245 vs 182 us)."""


@dataclass(frozen=True)
class NoiseParams:
    """What the paper's platform adds (SPEC §7); all off by default, all seeded.

    pose_std_m / yaw_std_deg: motion-capture noise on the measured poses (UGV and UAV).
    measurement_rate_hz: motion-capture rate; None samples every control period.
    latency_s: command latency (Wi-Fi), rounded to whole control periods, at most 32.
    floor_std: floor unevenness, relative std of each wheel's ground speed per substep."""

    pose_std_m: float = P.POSE_NOISE.default
    yaw_std_deg: float = P.YAW_NOISE.default
    measurement_rate_hz: float | None = P.MOCAP_RATE.default
    latency_s: float = P.LATENCY.default
    floor_std: float = P.FLOOR_NOISE.default

    def validate(self) -> None:
        """Raise ParameterError naming the run option outside its bounds."""
        P.POSE_NOISE.check(self.pose_std_m)
        P.YAW_NOISE.check(self.yaw_std_deg)
        P.MOCAP_RATE.check(self.measurement_rate_hz)
        P.LATENCY.check(self.latency_s)
        P.FLOOR_NOISE.check(self.floor_std)


MAX_STEPS = 10**9
"""Control periods of one case: duration / dt is at most this (1e5 s at 1e-4 s)."""


@dataclass(frozen=True, eq=False)
class Case:
    """One simulation: a target, a controller, the vehicle and what the platform adds.
    duration_s may be math.inf for a run without an end (a live session)."""

    target: TargetSpec
    controller: ControllerSpec
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    noise: NoiseParams = field(default_factory=NoiseParams)
    metrics: MetricParams = field(default_factory=MetricParams)
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)  # x [m], y [m], yaw [rad]
    formation_offset_m: tuple[float, float] = (0.0, 0.0)  # reference = UAV + offset (world)
    seed: int = 0
    duration_s: float = 20.0
    dt_s: float = DEFAULT_DT_S
    substeps: int = 1  # physics substeps per control period

    @property
    def n_steps(self) -> int | None:
        """Control periods to run; None for a case without an end."""
        if math.isinf(self.duration_s):
            return None
        return max(1, round(self.duration_s / self.dt_s))

    def latency_steps(self) -> int:
        return round(self.noise.latency_s / self.dt_s)

    def measure_every(self) -> int:
        rate = self.noise.measurement_rate_hz
        return 1 if rate is None else max(1, round(1.0 / (rate * self.dt_s)))

    def steady_from_s(self) -> float:
        """Start of the steady-state window: the last steady_window_s of the run."""
        n = self.n_steps
        if n is None:
            return math.inf
        return n * self.dt_s - self.metrics.steady_window_s - 1e-9

    def validate(self) -> None:
        """Raise ParameterError naming the run option that the engine cannot run (its
        bounds: sim.params). Validated once: a case is immutable, so a second call (the
        pool's, after the builder's) returns at once."""
        if self._valid:
            return
        self.vehicle.validate()
        self.controller.validate()
        self.metrics.validate()
        self.noise.validate()
        P.DT.check(self.dt_s)
        P.check_latency(self.noise.latency_s, self.dt_s)
        x, y, yaw_rad = self.start
        P.START.check((x, y, 0.0))
        high = P.START.high
        assert high is not None
        # The bound is in degrees (what a person types); build_case converts the degrees to
        # radians, so the bound is compared converted the same way (exactly at the edge).
        if not (math.isfinite(yaw_rad) and abs(yaw_rad) <= math.radians(high)):
            raise P.ParameterError(
                P.START.name,
                f"value 3 must be finite and in {P.START.bounds_text()} deg "
                f"(got {math.degrees(yaw_rad)!r} deg)",
            )
        P.OFFSET.check(self.formation_offset_m)
        if not (math.isinf(self.duration_s) and self.duration_s > 0):
            P.DURATION.check(self.duration_s)
        n = self.n_steps
        if n is not None and n > MAX_STEPS:
            raise P.ParameterError(
                P.DURATION.name, f"duration / dt is at most {MAX_STEPS:g} control periods"
            )
        P.SUBSTEPS.check(self.substeps)
        P.SEED.check(self.seed)
        object.__setattr__(self, "_valid", True)

    _valid: bool = field(default=False, init=False, repr=False, compare=False)


def pack_case(fp: np.ndarray, ip: np.ndarray, c: Case) -> None:
    """Write a case's parameters into one robot's rows of fp and ip (not the pool indices
    I_KB, I_TBL_START and I_TBL_LEN, which the pool owns)."""
    v, ctl, sm = c.vehicle, c.controller, c.controller.smoothing
    fp[:] = 0.0
    fp[L.P_X0], fp[L.P_Y0], fp[L.P_YAW0] = c.start
    fp[L.P_R] = v.wheel_radius_m
    fp[L.P_TRACK] = v.track_m
    fp[L.P_WHEEL_MAX] = v.wheel_speed_max_rad_s
    fp[L.P_WHEEL_ACC] = v.wheel_accel_max_rad_s2
    fp[L.P_WHEEL_TAU] = v.wheel_tau_s
    fp[L.P_SCALE] = v.command_scale
    fp[L.P_V_MAX] = v.speed_max_m_s
    fp[L.P_W_MAX] = v.turn_rate_max_rad_s
    fp[L.P_GAIN0 : L.P_GAIN0 + 6] = ctl.gains
    fp[L.P_HALF_L] = sm.distance_band_m / 2.0
    fp[L.P_HALF_A] = math.radians(sm.angle_band_deg) / 2.0
    fp[L.P_WINDOW] = sm.window_s
    fp[L.P_SW_TAU] = sm.gain_filter_tau_s
    fp[L.P_SW_RATE_L] = sm.rate_limit_linear
    fp[L.P_SW_RATE_A] = sm.rate_limit_angular
    fp[L.P_DTAU] = ctl.derivative_tau_s
    fp[L.P_SIG_POS] = c.noise.pose_std_m
    fp[L.P_SIG_YAW] = math.radians(c.noise.yaw_std_deg)
    fp[L.P_SIG_FLOOR] = c.noise.floor_std
    fp[L.P_OFF_X], fp[L.P_OFF_Y] = c.formation_offset_m
    fp[L.P_TOL] = c.metrics.tolerance_m
    fp[L.P_SS_FROM] = c.steady_from_s()
    fp[L.P_HEAD_VMIN] = c.metrics.heading_speed_min_m_s
    fp[L.P_ARRIVE] = ctl.arrival_radius_m
    fp[L.P_TGT0 : L.P_TGT0 + len(c.target.params)] = c.target.params
    pp = ctl.pursuit
    fp[pursuit.P_PP_LOOKAHEAD] = pp.lookahead_m
    fp[pursuit.P_PP_GAIN] = pp.speed_gain
    fp[pursuit.P_PP_STANDOFF] = pp.standoff_m
    fp[pursuit.P_PP_SPACING] = pp.track_spacing_m
    fp[fuzzy.P_FZ_OVERLAP_L] = ctl.fuzzy.overlap_l
    fp[fuzzy.P_FZ_OVERLAP_A] = ctl.fuzzy.overlap_a
    fp[fuzzy.P_FZ_TNORM] = ctl.fuzzy.tnorm_code
    ip[:] = 0
    ip[L.I_CTRL] = ctl.kind
    ip[L.I_SMOOTH] = ctl.smoothing_code
    ip[L.I_SEED] = c.seed
    ip[L.I_LATENCY] = c.latency_steps()
    ip[L.I_MEAS_EVERY] = c.measure_every()
    ip[L.I_TGT_KIND] = c.target.kind
    ip[L.I_SUBSTEPS] = c.substeps


def reset_state(state: np.ndarray, fp: np.ndarray) -> None:
    """Robots back at their start pose, controllers and metrics cleared (rows of state)."""
    state[:] = 0.0
    state[:, L.S_X] = fp[:, L.P_X0]
    state[:, L.S_Y] = fp[:, L.P_Y0]
    state[:, L.S_YAW] = fp[:, L.P_YAW0]
    state[:, L.S_RULE_PREV] = -1.0
    for i in range(state.shape[0]):
        initial_metrics(state[i], float(fp[i, L.P_YAW0]))


def _pick_kernel(parallel: bool | None, robots: int, steps: int) -> Any:
    if parallel is None:
        parallel = robots > CHUNK_ROBOTS and robots * steps >= PARALLEL_FROM_ROBOT_STEPS
    return advance_parallel if parallel else advance_serial


def _grown(arr: np.ndarray, rows: int) -> np.ndarray:
    out = np.zeros((rows, *arr.shape[1:]), dtype=arr.dtype)
    out[: len(arr)] = arr
    return out


class _TablePool:
    """The rule tables in use, padded to one shape, with a reference count per table."""

    def __init__(self) -> None:
        self.tables: list[RuleTable | None] = []
        self.refs: list[int] = []
        self.index: dict[int, int] = {}
        self._alloc(1, 1, 1, 1)

    def _alloc(self, k: int, t: int, rows: int, cols: int) -> None:
        self.dthr = np.zeros((k, t))
        self.dabove = np.zeros((k, t), dtype=np.bool_)
        self.athr = np.zeros((k, t))
        self.aabove = np.zeros((k, t), dtype=np.bool_)
        self.nd = np.zeros(k, dtype=np.int64)
        self.na = np.zeros(k, dtype=np.int64)
        self.gains = np.zeros((k, rows, cols, 6))

    def _write(self, j: int, tbl: RuleTable) -> None:
        nd, na = len(tbl.distance_thresholds_m), len(tbl.angle_thresholds_rad)
        self.nd[j], self.na[j] = nd, na
        self.dthr[j] = 0.0
        self.athr[j] = 0.0
        self.gains[j] = 0.0
        self.dthr[j, :nd] = tbl.distance_thresholds_m
        self.dabove[j, :nd] = tbl.distance_above
        self.athr[j, :na] = tbl.angle_thresholds_rad
        self.aabove[j, :na] = tbl.angle_above
        self.gains[j, : tbl.n_rows, : tbl.n_cols] = tbl.gains

    def acquire(self, tbl: RuleTable) -> int:
        j = self.index.get(id(tbl))
        if j is not None:
            self.refs[j] += 1
            return j
        free = [i for i, r in enumerate(self.refs) if r == 0]
        j = free[0] if free else len(self.tables)
        if not free:
            self.tables.append(None)
            self.refs.append(0)
        k, t = self.dthr.shape
        _, rows, cols, _ = self.gains.shape
        need_t = max(t, len(tbl.distance_thresholds_m), len(tbl.angle_thresholds_rad))
        need = (max(k, 2 * k if j >= k else k), need_t, max(rows, tbl.n_rows),
                max(cols, tbl.n_cols))  # fmt: skip
        if need != (k, t, rows, cols):
            self._alloc(*need)
            for i, old in enumerate(self.tables):
                if old is not None:
                    self._write(i, old)
        self.tables[j] = tbl
        self.refs[j] = 1
        self.index[id(tbl)] = j
        self._write(j, tbl)
        return j

    def release(self, j: int) -> None:
        self.refs[j] -= 1
        if self.refs[j] == 0:
            tbl = self.tables[j]
            assert tbl is not None
            del self.index[id(tbl)]
            self.tables[j] = None


class Pool:
    """Slots of robots stepped together. Between two calls of `advance`, slots may be added,
    removed, reset, paused and resumed, and given another rule table or target; nothing
    done to one slot changes another's state.

    Arrays grow as needed; slots keep their numbers. Each robot's clock counts its control
    periods; a case with an end stops there (`done`), one without runs until removed.
    """

    def __init__(self, capacity: int = 64, dt_s: float = DEFAULT_DT_S,
                 parallel: bool | None = None) -> None:  # fmt: skip
        if capacity < 1:
            raise ValueError("a pool needs a capacity of at least one slot")
        self.dt_s = dt_s
        self.parallel = parallel
        self.cases: list[Case | None] = []
        self._tables = _TablePool()
        self._traj: dict[int, tuple[np.ndarray, int]] = {}  # id -> (table, refs)
        self._traj_start: dict[int, int] = {}
        self.tbl_t = np.zeros(1)
        self.tbl_x = np.zeros(1)
        self.tbl_y = np.zeros(1)
        self.state = np.zeros((0, L.N_STATE))
        self.fp = np.zeros((0, L.N_PARAM))
        self.ip = np.zeros((0, L.N_IPARAM), dtype=np.int64)
        self.clock = np.zeros(0, dtype=np.int64)  # control periods done, per slot
        self.end = np.zeros(0, dtype=np.int64)  # the case's number of periods; -1: no end
        self.active = np.zeros(0, dtype=np.bool_)
        self._alloc(capacity)

    # --- storage --------------------------------------------------------------------------

    def _alloc(self, capacity: int) -> None:
        self.state = _grown(self.state, capacity)
        self.fp = _grown(self.fp, capacity)
        self.ip = _grown(self.ip, capacity)
        self.clock = _grown(self.clock, capacity)
        self.end = _grown(self.end, capacity)
        self.active = _grown(self.active, capacity)
        self.cases.extend([None] * (capacity - len(self.cases)))

    @property
    def capacity(self) -> int:
        return len(self.cases)

    @property
    def slots(self) -> list[int]:
        """The slots in use."""
        return [i for i, c in enumerate(self.cases) if c is not None]

    def world(self) -> World:
        t = self._tables
        return World(self.state, self.fp, self.ip, self.clock, t.dthr, t.dabove, t.nd, t.athr,
                     t.aabove, t.na, t.gains, self.tbl_t, self.tbl_x, self.tbl_y)  # fmt: skip

    def _case(self, slot: int) -> Case:
        c = self.cases[slot] if 0 <= slot < len(self.cases) else None
        if c is None:
            raise KeyError(f"slot {slot} is not in use")
        return c

    # --- recorded trajectories ------------------------------------------------------------

    def _acquire_traj(self, target: TargetSpec) -> tuple[int, int]:
        tbl = target.table
        if target.kind != TGT_TABLE or tbl is None:
            return 0, 0
        key = id(tbl)
        if key in self._traj:
            self._traj[key] = (tbl, self._traj[key][1] + 1)
        else:
            self._traj[key] = (tbl, 1)
            self._repack_trajectories()
        return self._traj_start[key], len(tbl)

    def _release_traj(self, target: TargetSpec) -> None:
        tbl = target.table
        if target.kind != TGT_TABLE or tbl is None:
            return
        key = id(tbl)
        t, refs = self._traj[key]
        if refs > 1:
            self._traj[key] = (t, refs - 1)
        else:
            del self._traj[key]  # its rows are dropped at the next repack

    def _repack_trajectories(self) -> None:
        starts: dict[int, int] = {}
        chunks = []
        offset = 0
        for key, (tbl, _refs) in self._traj.items():
            starts[key] = offset
            chunks.append(tbl)
            offset += len(tbl)
        packed = np.concatenate(chunks) if chunks else np.zeros((1, 4))
        self.tbl_t = np.ascontiguousarray(packed[:, 0])
        self.tbl_x = np.ascontiguousarray(packed[:, 1])
        self.tbl_y = np.ascontiguousarray(packed[:, 2])
        self._traj_start = starts
        for i, c in enumerate(self.cases):
            if c is not None and c.target.kind == TGT_TABLE and c.target.table is not None:
                self.ip[i, L.I_TBL_START] = starts[id(c.target.table)]

    # --- slots ----------------------------------------------------------------------------

    def add(self, case: Case, active: bool = True) -> int:
        """Put a case into a free slot (growing the pool if none is free); returns the slot.
        The robot starts at its start pose with its clock at 0."""
        case.validate()
        if case.dt_s != self.dt_s:
            raise ValueError(
                f"all cases of a pool share one control period ({self.dt_s:g} s; "
                f"got {case.dt_s:g} s)"
            )
        free = [i for i, c in enumerate(self.cases) if c is None]
        if not free:
            first = self.capacity
            self._alloc(2 * self.capacity)
            free = [first]
        slot = free[0]
        self._install(slot, case)
        self.active[slot] = active
        self.reset(slot)
        return slot

    def _install(self, slot: int, case: Case) -> None:
        pack_case(self.fp[slot], self.ip[slot], case)
        self.cases[slot] = case
        self.ip[slot, L.I_KB] = self._tables.acquire(case.controller.table)
        start, length = self._acquire_traj(case.target)
        self.ip[slot, L.I_TBL_START] = start
        self.ip[slot, L.I_TBL_LEN] = length
        n = case.n_steps
        self.end[slot] = -1 if n is None else n

    def _uninstall(self, slot: int) -> Case:
        case = self._case(slot)
        self._tables.release(int(self.ip[slot, L.I_KB]))
        self._release_traj(case.target)
        return case

    def remove(self, slot: int) -> None:
        """Free a slot; its robot is gone."""
        self._uninstall(slot)
        self.cases[slot] = None
        self.active[slot] = False
        self.clock[slot] = 0

    def reset(self, slot: int) -> None:
        """The robot back at its start pose: controller, metrics and clock cleared."""
        self._case(slot)
        reset_state(self.state[slot : slot + 1], self.fp[slot : slot + 1])
        self.clock[slot] = 0

    def pause(self, slot: int) -> None:
        self._case(slot)
        self.active[slot] = False

    def resume(self, slot: int) -> None:
        self._case(slot)
        self.active[slot] = True

    def replace(self, slot: int, case: Case) -> None:
        """Another case in the same slot, carrying the robot's state and clock on: its
        parameters (controller, vehicle, noise, target...) apply from the next step."""
        old_state = self.state[slot].copy()
        old_clock = self.clock[slot]
        case.validate()
        if case.dt_s != self.dt_s:
            raise ValueError("all cases of a pool share one control period")
        self._uninstall(slot)
        self._install(slot, case)
        self.state[slot] = old_state
        self.clock[slot] = old_clock
        self.fp[slot, L.P_SS_FROM] = case.steady_from_s()

    def set_table(self, slot: int, table: RuleTable) -> None:
        """Swap the rule table between two steps (of any shape). The controller's state
        carries on: the gains change at the next step (time smoothing keeps the old rule's
        gains in the robot's state, so it joins the new table's output smoothly)."""
        case = self._case(slot)
        ctl = replace(case.controller, table=table)
        if ctl.kind in (L.CTRL_PID, L.CTRL_PURE_PURSUIT):
            raise ValueError(f"{ctl.name} has no rule table")
        self.replace(slot, replace(case, controller=ctl))

    def set_target(self, slot: int, target: TargetSpec) -> None:
        """Another UAV trajectory from the next step on, read on the robot's own clock."""
        self.replace(slot, replace(self._case(slot), target=target))

    def set_target_position(self, slot: int, x_m: float, y_m: float) -> None:
        """Hold the UAV at (x, y) [m] from the next step on (a UAV dragged by hand)."""
        case = self._case(slot)
        if case.target.kind == TGT_HOLD:
            tgt = hold(x_m, y_m, case.target.name)
            self.cases[slot] = replace(case, target=tgt)
            self.fp[slot, L.P_TGT0 : L.P_TGT0 + 2] = tgt.params
        else:
            self.set_target(slot, hold(x_m, y_m))

    def set_pose(self, slot: int, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Put the robot at (x, y) [m] with heading yaw [rad] before the next step, and take
        that as its measured pose (a pose measured outside, e.g. by motion capture on a real
        robot). O(1); the controller's state, the wheel speeds and the clock carry on."""
        self._case(slot)
        if not (math.isfinite(x_m) and math.isfinite(y_m) and math.isfinite(yaw_rad)):
            raise ValueError("a robot's pose must be finite")
        if max(abs(x_m), abs(y_m)) > MAX_ABS_COORD_M:
            raise ValueError(f"a robot's position must be within +-{MAX_ABS_COORD_M:g} m")
        yaw = wrap_angle(float(yaw_rad))
        st = self.state[slot]
        st[L.S_X], st[L.S_Y], st[L.S_YAW] = x_m, y_m, yaw
        st[L.S_MX], st[L.S_MY], st[L.S_MYAW] = x_m, y_m, yaw

    # --- stepping -------------------------------------------------------------------------

    def todo(self, steps: int | np.ndarray) -> np.ndarray:
        """Control periods each slot would advance by: steps (one number or one per slot)
        for active slots, cut at each case's end; 0 for paused, finished or free slots."""
        return self._plan(steps)[0]

    def _plan(self, steps: int | np.ndarray) -> tuple[np.ndarray, int, int]:
        want = np.asarray(steps, dtype=np.int64).reshape(-1)
        if want.shape[0] not in (1, self.capacity):
            raise ValueError(f"steps: one number or one per slot ({self.capacity})")
        todo = np.empty(self.capacity, dtype=np.int64)
        moving, most = plan(want, self.active, self.clock, self.end, todo)
        return todo, moving, most

    def advance(self, steps: int | np.ndarray = 1, record: bool = False) -> np.ndarray | None:
        """Step every active slot by `steps` control periods (one number, or one per slot).
        With record, return the records [capacity, max steps, N_REC] (columns:
        sim.layout.REC_FIELDS); slot i's first todo(steps)[i] rows are filled."""
        todo, moving, most = self._plan(steps)
        rec = np.empty((self.capacity, most if record else 0, L.N_REC))
        if most > 0:
            kernel = _pick_kernel(self.parallel, moving, most)
            kernel(self.dt_s, todo, rec, *self.world())
        return rec if record else None

    def done(self, slot: int) -> bool:
        """Whether the slot's case has run to its end."""
        self._case(slot)
        return bool(0 <= self.end[slot] <= self.clock[slot])

    def time_s(self, slot: int) -> float:
        """The slot's own simulation time: the start of its next control period [s]."""
        self._case(slot)
        return float(self.clock[slot]) * self.dt_s

    def metrics_of(self, slot: int) -> Metrics:
        """The slot's metrics so far (at least one period must have run)."""
        self._case(slot)
        return finalize(self.state[slot], self.dt_s)


class Batch(Pool):
    """Cases stepped together, each for its own duration: a pool filled once."""

    def __init__(self, cases: Sequence[Case], parallel: bool | None = None) -> None:
        if not cases:
            raise ValueError("a batch needs at least one case")
        super().__init__(len(cases), cases[0].dt_s, parallel)
        for c in cases:
            self.add(c)

    def run(self, n_steps: int | None = None, chunk_steps: int = 1000) -> list[Metrics]:
        """Run every case for n_steps (default: to its own end) and return the metrics.
        Chunking only bounds how long one kernel call runs; it changes no result."""
        limit = self.end.copy() if n_steps is None else np.full(self.capacity, n_steps)
        if n_steps is None and np.any(limit < 0):
            raise ValueError("a case without an end needs n_steps")
        while True:
            left = np.where(self.active, limit - self.clock, 0)
            if left.max() <= 0:
                break
            self.advance(np.minimum(np.maximum(left, 0), chunk_steps))
        return self.metrics()

    def metrics(self) -> list[Metrics]:
        """Every case's metrics, in the order of the cases."""
        return [self.metrics_of(i) for i in range(self.capacity)]


@dataclass(frozen=True)
class SwitchEvent:
    """A rule switch in a trace: when, from which rule to which, and the commands' jumps
    in that period (command units)."""

    t: float
    from_rule: int
    to_rule: int
    jump_linear: float
    jump_angular: float


@dataclass(frozen=True)
class Trace:
    """One row per control period; columns as sim.layout.REC_FIELDS. Angles in radians."""

    columns: dict[str, np.ndarray]
    rule_names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.columns["t"])

    @property
    def events(self) -> list[SwitchEvent]:
        """Every rule switch, with the jump of each command in the period it happened."""
        rule = self.columns["rule"]
        ul, ua = self.columns["u_linear"], self.columns["u_angular"]
        at = np.flatnonzero(rule[1:] != rule[:-1]) + 1
        return [SwitchEvent(float(self.columns["t"][k]), int(rule[k - 1]), int(rule[k]),
                            float(abs(ul[k] - ul[k - 1])), float(abs(ua[k] - ua[k - 1])))
                for k in at]  # fmt: skip

    def write_csv(self, path: str | Path) -> None:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow([*L.REC_FIELDS, "rule_name"])
            write_rows(w, np.column_stack([self.columns[n] for n in L.REC_FIELDS]),
                       self.rule_names)  # fmt: skip


def write_rows(writer: Any, rows: Iterable[np.ndarray], rule_names: Sequence[str]) -> None:
    """Trace rows (columns REC_FIELDS) as CSV, the rule's name last."""
    for row in rows:
        writer.writerow([f"{v:.10g}" for v in row] + [rule_names[int(row[L.R_RULE])]])


@dataclass(frozen=True)
class Result:
    trace: Trace
    metrics: Metrics


def simulate(case: Case, n_steps: int | None = None) -> Result:
    """One simulation with its trace: a batch of one, recorded."""
    batch = Batch([case], parallel=False)
    steps = case.n_steps if n_steps is None else n_steps
    if steps is None:
        raise ValueError("a case without an end needs n_steps")
    batch.end[0] = steps
    rec = batch.advance(steps, record=True)
    assert rec is not None
    cols = {name: rec[0, :, i].copy() for i, name in enumerate(L.REC_FIELDS)}
    return Result(Trace(cols, case.controller.table.rule_names), batch.metrics_of(0))


# --- tuning: many gain tables at once -----------------------------------------------------


class GainEvaluator:
    """K rule tables of one shape over a fixed set of cases: the cases are validated and packed
    once, then each call runs a generation of candidates (`__call__`) in one kernel call per
    chunk of steps, without building a Python object per candidate.

    Every case's rule table must have the gains' shape (rows, cols); their thresholds and
    sides are kept unless a call gives each candidate its own. For the traditional PID
    (rows = cols = 1) a candidate's one rule is its fixed gains.
    """

    def __init__(self, cases: Sequence[Case], parallel: bool | None = None,
                 chunk_steps: int = 1000) -> None:  # fmt: skip
        if not cases:
            raise ValueError("a gain evaluator needs at least one case")
        shape = cases[0].controller.table.shape
        for c in cases:
            if c.controller.table.shape != shape:
                raise ValueError(f"every case's rule table must have one shape {shape}")
            if c.n_steps is None:
                raise ValueError("every case of a gain evaluator needs an end")
        self.template = Batch(cases, parallel=False)  # validates; packs parameters, flights
        self.base = cases[0].controller.table
        self.shape = shape
        self.n_cases = len(cases)
        self.parallel = parallel
        self.chunk_steps = chunk_steps

    def __call__(
        self,
        gains: np.ndarray,
        distance_thresholds_m: np.ndarray | None = None,
        angle_thresholds_rad: np.ndarray | None = None,
        pairs: np.ndarray | None = None,
    ) -> np.ndarray:
        """gains [K, rows, cols, 6] (ordered as GAIN_NAMES); thresholds [K, rows - 1] /
        [K, cols - 1] or None; pairs: bool [K, n_cases], the (candidate, case) pairs to run
        (None: all). Returns metrics [K, n_cases, len(METRIC_COLUMNS)] (None, and the pairs
        not run, as NaN). A pair's metrics do not depend on which other pairs run."""
        # Always a writable copy: numba compiles the kernel once per argument type, and a
        # read-only array (a RuleTable's gains, as the reference's evaluation passes them) is
        # another type, so one such call compiled the whole kernel a second time (minutes
        # inside the first search of `tune` on a loaded machine).
        gains = np.array(gains, dtype=np.float64, order="C", copy=True)
        rows, cols = self.shape
        if gains.ndim != 4 or gains.shape[1:] != (rows, cols, 6):
            raise ValueError(f"gains must have shape [K, {rows}, {cols}, 6]")
        k = gains.shape[0]
        if k < 1:
            raise ValueError("evaluate at least one candidate")
        if not np.all(np.isfinite(gains)) or gains.min() < 0.0:
            raise ValueError("every gain must be finite and >= 0")
        base, template, n = self.base, self.template, self.n_cases
        nd, na = rows - 1, cols - 1
        width = max(1, nd, na)
        dthr = np.zeros((k, width))
        athr = np.zeros((k, width))
        dabove = np.zeros((k, width), dtype=np.bool_)
        aabove = np.zeros((k, width), dtype=np.bool_)
        dthr[:, :nd] = base.distance_thresholds_m if distance_thresholds_m is None else (
            distance_thresholds_m)  # fmt: skip
        athr[:, :na] = base.angle_thresholds_rad if angle_thresholds_rad is None else (
            angle_thresholds_rad)  # fmt: skip
        dabove[:, :nd] = base.distance_above
        aabove[:, :na] = base.angle_above
        _check_candidate_thresholds(dthr[:, :nd], athr[:, :na])
        fp = np.tile(template.fp, (k, 1))
        ip = np.tile(template.ip, (k, 1))
        ip[:, L.I_KB] = np.repeat(np.arange(k), n)
        pid = ip[:, L.I_CTRL] == L.CTRL_PID
        if pid.any():
            fp[pid, L.P_GAIN0 : L.P_GAIN0 + 6] = gains[ip[pid, L.I_KB], 0, 0]
        state = np.tile(template.state, (k, 1))
        clock = np.zeros(k * n, dtype=np.int64)
        end = np.tile(template.end, k)
        rows_run = None
        if pairs is not None:
            mask = np.asarray(pairs, dtype=np.bool_)
            if mask.shape != (k, n):
                raise ValueError(f"pairs must have shape [{k}, {n}] (candidates, cases)")
            rows_run = np.flatnonzero(mask.reshape(-1))
            if len(rows_run) == 0:
                return np.full((k, n, len(METRIC_COLUMNS)), np.nan)
            fp, ip, state = fp[rows_run], ip[rows_run], state[rows_run]
            clock, end = clock[rows_run], end[rows_run]
        world = World(state, fp, ip, clock, dthr, dabove, np.full(k, nd, np.int64), athr,
                      aabove, np.full(k, na, np.int64), gains, template.tbl_t, template.tbl_x,
                      template.tbl_y)  # fmt: skip
        rec = np.empty((len(state), 0, L.N_REC))
        while True:
            left = end - clock
            if int(left.max()) <= 0:
                break
            todo = np.minimum(left, self.chunk_steps)
            kernel = _pick_kernel(self.parallel, len(state), int(todo.max()))
            kernel(template.dt_s, todo, rec, *world)
        metrics = finalize_array(state, template.dt_s)
        if rows_run is not None:
            out = np.full((k * n, len(METRIC_COLUMNS)), np.nan)
            out[rows_run] = metrics
            metrics = out
        return metrics.reshape(k, n, len(METRIC_COLUMNS))


def _check_candidate_thresholds(dthr: np.ndarray, athr: np.ndarray) -> None:
    """Each candidate's thresholds [K, rows - 1] / [K, cols - 1] strictly increasing within
    their bounds; ParameterError naming the threshold otherwise."""
    if dthr.shape[1] and (np.any(np.diff(dthr, axis=1) <= 0.0) or np.any(dthr <= 0.0)
                          or np.any(dthr > P.MAX_DISTANCE_THRESHOLD_M)):  # fmt: skip
        raise P.ParameterError(
            P.DISTANCE_THRESHOLD.name,
            f"each candidate's must increase strictly in {P.DISTANCE_THRESHOLD.bounds_text()}",
        )
    if athr.shape[1] and (np.any(np.diff(athr, axis=1) <= 0.0) or np.any(athr <= 0.0)
                          or np.any(athr >= math.pi)):  # fmt: skip
        raise P.ParameterError(P.ANGLE_THRESHOLD.name, "each candidate's must be strictly "
                               "increasing in (0, pi) rad")  # fmt: skip


def evaluate_gains(
    cases: Sequence[Case],
    gains: np.ndarray,
    distance_thresholds_m: np.ndarray | None = None,
    angle_thresholds_rad: np.ndarray | None = None,
    parallel: bool | None = None,
    chunk_steps: int = 1000,
    pairs: np.ndarray | None = None,
) -> np.ndarray:
    """K rule tables of one shape over a set of cases, in one kernel call per chunk of steps:
    `GainEvaluator(cases)(gains, ...)` (see there). Returns metrics
    [K, len(cases), len(METRIC_COLUMNS)] (None as NaN)."""
    return GainEvaluator(cases, parallel, chunk_steps)(
        gains, distance_thresholds_m, angle_thresholds_rad, pairs
    )
