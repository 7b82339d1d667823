"""Runs: a `Case` says what to simulate; a `Batch` steps any number of cases together through
the one kernel (`sim.kernel.advance_*`), a single simulation being a batch of one.

Memory is O(N) for N cases: the kernel keeps the metrics online, and a trace is kept only when
asked for (one row per control period of the one case it is asked of).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim import layout as L
from sim.controllers import ControllerSpec
from sim.kernel import advance_parallel, advance_serial
from sim.metrics import MetricParams, Metrics, finalize
from sim.metrics import initial as initial_metrics
from sim.target import TGT_TABLE, TargetSpec
from sim.vehicle import VehicleParams

DEFAULT_DT_S = 0.02  # 50 Hz control period
PARALLEL_FROM = 64  # robots; below this the serial build is faster


@dataclass(frozen=True)
class NoiseParams:
    """What the paper's platform adds (SPEC §7); all off by default, all seeded.

    pose_std_m / yaw_std_deg: motion-capture noise on the measured poses (UGV and UAV).
    measurement_rate_hz: motion-capture rate; None samples every control period.
    latency_s: command latency (Wi-Fi), rounded to whole control periods, at most 32.
    floor_std: floor unevenness, relative std of each wheel's ground speed per substep."""

    pose_std_m: float = 0.0
    yaw_std_deg: float = 0.0
    measurement_rate_hz: float | None = None
    latency_s: float = 0.0
    floor_std: float = 0.0


@dataclass(frozen=True, eq=False)
class Case:
    """One simulation: a target, a controller, the vehicle and what the platform adds."""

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
    def n_steps(self) -> int:
        return max(1, round(self.duration_s / self.dt_s))

    def latency_steps(self) -> int:
        return round(self.noise.latency_s / self.dt_s)

    def measure_every(self) -> int:
        rate = self.noise.measurement_rate_hz
        return 1 if rate is None else max(1, round(1.0 / (rate * self.dt_s)))

    def validate(self) -> None:
        self.vehicle.validate()
        self.controller.validate()
        self.metrics.validate()
        nz = self.noise
        for name in ("pose_std_m", "yaw_std_deg", "latency_s", "floor_std"):
            v = getattr(nz, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"noise.{name} must be finite and >= 0 (got {v!r})")
        if nz.floor_std > 0.5:
            raise ValueError("noise.floor_std must be <= 0.5")
        if nz.measurement_rate_hz is not None and not (
            math.isfinite(nz.measurement_rate_hz) and nz.measurement_rate_hz > 0.0
        ):
            raise ValueError("noise.measurement_rate_hz must be > 0")
        if self.latency_steps() > L.MAX_LATENCY_STEPS:
            raise ValueError(
                f"noise.latency_s is at most {L.MAX_LATENCY_STEPS * self.dt_s:g} s "
                f"({L.MAX_LATENCY_STEPS} control periods)"
            )
        if not all(
            math.isfinite(v) and abs(v) <= 1e4 for v in (*self.start, *self.formation_offset_m)
        ):
            raise ValueError("start pose and formation offset must be finite, within 1e4")
        if not (math.isfinite(self.dt_s) and 1e-4 <= self.dt_s <= 1.0):
            raise ValueError(f"dt must be in [0.0001, 1] s (got {self.dt_s!r})")
        if not (math.isfinite(self.duration_s) and 0.0 < self.duration_s <= 1e5):
            raise ValueError(f"duration must be in (0, 1e5] s (got {self.duration_s!r})")
        if not (1 <= self.substeps <= 100):
            raise ValueError("substeps must be in [1, 100]")
        if not (0 <= self.seed < 2**63):
            raise ValueError("seed must be in [0, 2^63)")


class Batch:
    """N cases stepped together. `advance` moves all of them by some control periods."""

    def __init__(self, cases: Sequence[Case], parallel: bool | None = None) -> None:
        if not cases:
            raise ValueError("a batch needs at least one case")
        dt = cases[0].dt_s
        for c in cases:
            c.validate()
            if c.dt_s != dt:
                raise ValueError("all cases of a batch share one control period")
        self.cases = list(cases)
        self.dt_s = dt
        self.step_index = 0
        n = len(cases)
        self._kernel = (
            advance_parallel
            if (n >= PARALLEL_FROM if parallel is None else parallel)
            else advance_serial
        )
        self._pack_tables()
        self.fp = np.zeros((n, L.N_PARAM))
        self.ip = np.zeros((n, L.N_IPARAM), dtype=np.int64)
        self.state = np.zeros((n, L.N_STATE))
        for i, c in enumerate(cases):
            self._pack_case(i, c)
        self.reset()

    def _pack_tables(self) -> None:
        tables: list = []
        ids: dict[int, int] = {}
        for c in self.cases:
            if id(c.controller.table) not in ids:
                ids[id(c.controller.table)] = len(tables)
                tables.append(c.controller.table)
        self._kb_of = [ids[id(c.controller.table)] for c in self.cases]
        k = len(tables)
        max_t = max(
            1, *(max(len(t.distance_thresholds_m), len(t.angle_thresholds_rad)) for t in tables)
        )
        max_r = max(t.n_rows for t in tables)
        max_c = max(t.n_cols for t in tables)
        self.kb_dthr = np.zeros((k, max_t))
        self.kb_dabove = np.zeros((k, max_t), dtype=np.bool_)
        self.kb_athr = np.zeros((k, max_t))
        self.kb_aabove = np.zeros((k, max_t), dtype=np.bool_)
        self.kb_nd = np.zeros(k, dtype=np.int64)
        self.kb_na = np.zeros(k, dtype=np.int64)
        self.kb_gains = np.zeros((k, max_r, max_c, 6))
        for j, t in enumerate(tables):
            nd, na = len(t.distance_thresholds_m), len(t.angle_thresholds_rad)
            self.kb_nd[j], self.kb_na[j] = nd, na
            self.kb_dthr[j, :nd] = t.distance_thresholds_m
            self.kb_dabove[j, :nd] = t.distance_above
            self.kb_athr[j, :na] = t.angle_thresholds_rad
            self.kb_aabove[j, :na] = t.angle_above
            self.kb_gains[j, : t.n_rows, : t.n_cols] = t.gains
        starts: dict[int, int] = {}
        chunks = []
        offset = 0
        for c in self.cases:
            tbl = c.target.table
            if c.target.kind == TGT_TABLE and tbl is not None and id(tbl) not in starts:
                starts[id(tbl)] = offset
                chunks.append(tbl)
                offset += len(tbl)
        self._tbl_start = starts
        packed = np.concatenate(chunks) if chunks else np.zeros((1, 4))
        self.tbl_t = np.ascontiguousarray(packed[:, 0])
        self.tbl_x = np.ascontiguousarray(packed[:, 1])
        self.tbl_y = np.ascontiguousarray(packed[:, 2])

    def _pack_case(self, i: int, c: Case) -> None:
        fp, ip, v, ctl = self.fp[i], self.ip[i], c.vehicle, c.controller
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
        fp[L.P_HALF_L] = ctl.distance_band_m / 2.0
        fp[L.P_HALF_A] = math.radians(ctl.angle_band_deg) / 2.0
        fp[L.P_WINDOW] = ctl.window_s
        fp[L.P_DTAU] = ctl.derivative_tau_s
        fp[L.P_SIG_POS] = c.noise.pose_std_m
        fp[L.P_SIG_YAW] = math.radians(c.noise.yaw_std_deg)
        fp[L.P_SIG_FLOOR] = c.noise.floor_std
        fp[L.P_OFF_X], fp[L.P_OFF_Y] = c.formation_offset_m
        fp[L.P_TOL] = c.metrics.tolerance_m
        fp[L.P_SS_FROM] = c.n_steps * c.dt_s - c.metrics.steady_window_s - 1e-9
        fp[L.P_HEAD_VMIN] = c.metrics.heading_speed_min_m_s
        fp[L.P_TGT0 : L.P_TGT0 + len(c.target.params)] = c.target.params
        ip[L.I_CTRL] = ctl.kind
        ip[L.I_SMOOTH] = ctl.smoothing_code
        ip[L.I_KB] = self._kb_of[i]
        ip[L.I_SEED] = c.seed
        ip[L.I_LATENCY] = c.latency_steps()
        ip[L.I_MEAS_EVERY] = c.measure_every()
        ip[L.I_TGT_KIND] = c.target.kind
        if c.target.kind == TGT_TABLE and c.target.table is not None:
            ip[L.I_TBL_START] = self._tbl_start[id(c.target.table)]
            ip[L.I_TBL_LEN] = len(c.target.table)
        ip[L.I_SUBSTEPS] = c.substeps

    def reset(self) -> None:
        """Every robot back at its start pose, controllers and metrics cleared."""
        s = self.state
        s[:] = 0.0
        s[:, L.S_X] = self.fp[:, L.P_X0]
        s[:, L.S_Y] = self.fp[:, L.P_Y0]
        s[:, L.S_YAW] = self.fp[:, L.P_YAW0]
        s[:, L.S_RULE_PREV] = -1.0
        for i in range(len(self.cases)):
            initial_metrics(s[i], float(self.fp[i, L.P_YAW0]))
        self.step_index = 0

    def advance(self, n_steps: int, record: bool = False) -> np.ndarray | None:
        """Step every robot by n_steps control periods. With record, return the records
        [N, n_steps, N_REC] (columns: sim.layout.REC_FIELDS)."""
        rec = np.empty((len(self.cases), n_steps if record else 0, L.N_REC))
        self._kernel(
            self.state, self.fp, self.ip, self.kb_dthr, self.kb_dabove, self.kb_nd,
            self.kb_athr, self.kb_aabove, self.kb_na, self.kb_gains, self.tbl_t, self.tbl_x,
            self.tbl_y, self.dt_s, self.step_index, n_steps, rec,
        )  # fmt: skip
        self.step_index += n_steps
        return rec if record else None

    def run(self, n_steps: int | None = None, chunk_steps: int = 1000) -> list[Metrics]:
        """Run every case for n_steps (default: the first case's duration) and return the
        metrics. Chunking only bounds how long one kernel call runs; it changes no result."""
        total = self.cases[0].n_steps if n_steps is None else n_steps
        while self.step_index < total:
            self.advance(min(chunk_steps, total - self.step_index))
        return self.metrics()

    def metrics(self) -> list[Metrics]:
        return [finalize(self.state[i], self.dt_s) for i in range(len(self.cases))]


@dataclass(frozen=True)
class Trace:
    """One row per control period; columns as sim.layout.REC_FIELDS. Angles in radians."""

    columns: dict[str, np.ndarray]
    rule_names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.columns["t"])

    def write_csv(self, path: str | Path) -> None:
        names = list(self.columns)
        data = np.column_stack([self.columns[n] for n in names])
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow([*names, "rule_name"])
            for row in data:
                rule = int(row[L.R_RULE])
                w.writerow([f"{v:.10g}" for v in row] + [self.rule_names[rule]])


@dataclass(frozen=True)
class Result:
    trace: Trace
    metrics: Metrics


def simulate(case: Case, n_steps: int | None = None) -> Result:
    """One simulation with its trace: a batch of one, recorded."""
    batch = Batch([case], parallel=False)
    rec = batch.advance(case.n_steps if n_steps is None else n_steps, record=True)
    assert rec is not None
    cols = {name: rec[0, :, i].copy() for i, name in enumerate(L.REC_FIELDS)}
    return Result(Trace(cols, case.controller.table.rule_names), batch.metrics()[0])
