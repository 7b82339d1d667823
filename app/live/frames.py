"""Telemetry frames and events as clients get them, built from what a tick published (plain
functions over records, no state): `build_frame`, `rest_row` (where a session stands before
its first step), `metrics_dicts`, and `frame_text` (the JSON a websocket sends)."""

from __future__ import annotations

import math
import time
from typing import Any, Literal

import msgspec
import numpy as np

from sim import layout as L
from sim.controllers import ControllerSpec
from sim.engine import Case
from sim.expert import GAIN_NAMES, infer, wrap_angle
from sim.metrics import METRIC_COLUMNS, finalize_array
from sim.schedule import scheduled_gains_at
from sim.target import TGT_HOLD, TGT_TABLE

State = Literal["running", "paused", "error"]
UAV_ALTITUDE_M = 1.5
"""Display altitude of the UAV in built-in scenarios (a recorded one has its z column)."""


def finite(value: Any) -> Any:
    """NaN and infinities as None, recursively (JSON cannot carry them)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    return value


_METRIC_KEYS = [
    (name.rsplit("_", 1)[0], name.rsplit("_", 1)[1]) if "jump" in name else (name, None)
    for name in METRIC_COLUMNS
]


def metrics_dict(values: list[float]) -> dict[str, Any]:
    """A row of sim.metrics.finalize_array as Metrics.to_dict() gives it; NaN as None."""
    out: dict[str, Any] = {}
    for (key, sub), v in zip(_METRIC_KEYS, values, strict=True):
        value: Any = None if v != v else (int(v) if key == "rule_switches" else v)
        if sub is None:
            out[key] = value
        else:
            out.setdefault(key, {})[sub] = value
    return out


def metrics_dicts(states: list[np.ndarray], dt_s: float) -> list[dict[str, Any]]:
    """Running metrics of robots' states (rows of Pool.state), at once; {} for a robot that
    has not run a period yet."""
    out: list[dict[str, Any]] = [{} for _ in states]
    ran = [i for i, st in enumerate(states) if st[L.S_N] >= 1]
    if ran:
        rows = np.stack([states[i] for i in ran])
        for i, values in zip(ran, finalize_array(rows, dt_s).tolist(), strict=True):
            out[i] = metrics_dict(values)
    return out


def uav_z(case: Case, t: float | np.ndarray) -> float | np.ndarray:
    """The UAV's altitude [m] at time t: a recorded trajectory's z, else UAV_ALTITUDE_M."""
    tgt = case.target
    if tgt.kind == TGT_TABLE and tgt.table is not None:
        z = np.interp(t, tgt.table[:, 0], tgt.table[:, 3])
        return float(z) if np.ndim(z) == 0 else z
    return UAV_ALTITUDE_M


def rest_row(case: Case, state: np.ndarray, t: float) -> np.ndarray:
    """A record of where a robot stands before its first step (after a reset): the pose,
    the reference point and the rule that matches them (eq. 6-11, Table 1); commands 0."""
    row = np.zeros(L.N_REC)
    tgt = case.target
    tx, ty = (tgt.params[0], tgt.params[1]) if tgt.kind == TGT_HOLD else tgt.position(t)
    tx += case.formation_offset_m[0]
    ty += case.formation_offset_m[1]
    x, y, yaw = float(state[L.S_X]), float(state[L.S_Y]), float(state[L.S_YAW])
    e_l = math.hypot(tx - x, ty - y)
    e_a = wrap_angle(math.atan2(ty - y, tx - x) - yaw) if e_l > 0 else 0.0
    ctl: ControllerSpec = case.controller
    sm = ctl.smoothing
    bands = (sm.distance_band_m, math.radians(sm.angle_band_deg)) if sm.mode == "error" else (
        0.0, 0.0)  # fmt: skip
    inf = infer(ctl.table, e_l, e_a, *bands)
    row[[L.R_T, L.R_X, L.R_Y, L.R_YAW, L.R_TX, L.R_TY, L.R_EL, L.R_EA, L.R_RULE]] = (
        t, x, y, yaw, tx, ty, e_l, e_a, inf.rule)  # fmt: skip
    if ctl.kind in (L.CTRL_PID, L.CTRL_PURE_PURSUIT):
        row[L.R_GAIN0 : L.R_GAIN0 + 6] = ctl.gains
        row[L.R_SHARE] = 1.0
    elif ctl.kind == L.CTRL_SCHEDULED:  # the gains interpolated (sim.schedule), no cubic
        gains, rule, share = scheduled_gains_at(ctl.table, e_l, e_a)
        row[L.R_GAIN0 : L.R_GAIN0 + 6] = gains
        row[L.R_RULE] = rule
        row[L.R_SHARE] = share
    else:
        row[L.R_GAIN0 : L.R_GAIN0 + 6] = list(inf.gains.values())
        row[L.R_SHARE] = inf.share
        row[L.R_CUBIC0 : L.R_CUBIC0 + 8] = (*inf.distance_cubic, *inf.angle_cubic)
    return row


def build_frame(
    session_id: str,
    row: np.ndarray,
    uav_z: float,
    offset: tuple[float, float],
    rule_names: tuple[str, ...],
    metrics: dict[str, Any],
    state: State,
) -> dict[str, Any]:
    """The telemetry frame of one record row (sim.layout.REC_FIELDS): what the websocket
    sends and the 3D view draws. Angles in radians, distances in metres."""
    r = row.tolist()
    c = L.R_CUBIC0
    rule = int(r[L.R_RULE])
    return {
        "type": "frame",
        "session": session_id,
        "t": r[L.R_T],
        "wall": time.time(),
        "ugv": {"x": r[L.R_X], "y": r[L.R_Y], "yaw": r[L.R_YAW]},
        "uav": {"x": r[L.R_TX] - offset[0], "y": r[L.R_TY] - offset[1], "z": uav_z},
        "reference": {"x": r[L.R_TX], "y": r[L.R_TY]},
        "e_l": r[L.R_EL],
        "e_a": r[L.R_EA],
        "rule": {"index": rule, "name": rule_names[rule] if 0 <= rule < len(rule_names) else ""},
        "gains": dict(zip(GAIN_NAMES, r[L.R_GAIN0 : L.R_GAIN0 + 6], strict=True)),
        "smooth_weight": r[L.R_SHARE],
        "cubic": {"linear": r[c : c + 4], "angular": r[c + 4 : c + 8]},
        "u": {
            "linear": r[L.R_UL],
            "angular": r[L.R_UA],
            "linear_raw": r[L.R_UL_RAW],
            "angular_raw": r[L.R_UA_RAW],
        },
        "metrics": metrics,
        "state": state,
    }


def switch_events(
    session_id: str, rows: np.ndarray, prev: np.ndarray | None, names: tuple[str, ...]
) -> list[dict[str, Any]]:
    """A "rule_switch" event for each change of rule in these new records (after `prev`,
    the record before them, if any)."""
    rule = rows[:, L.R_RULE]
    inside = np.any(rule[1:] != rule[:-1]) if len(rows) > 1 else False
    if not inside and (prev is None or prev[L.R_RULE] == rule[0]):
        return []
    full = rows if prev is None else np.vstack([prev, rows])
    r = full[:, L.R_RULE]
    out = []
    for i in np.flatnonzero(r[1:] != r[:-1]) + 1:
        a, b = int(r[i - 1]), int(r[i])
        out.append({
            "type": "event", "session": session_id, "t": float(full[i, L.R_T]),
            "kind": "rule_switch",
            "from": {"index": a, "name": names[a] if 0 <= a < len(names) else ""},
            "to": {"index": b, "name": names[b] if 0 <= b < len(names) else ""},
            "jump": {"linear": abs(float(full[i, L.R_UL] - full[i - 1, L.R_UL])),
                     "angular": abs(float(full[i, L.R_UA] - full[i - 1, L.R_UA]))},
        })  # fmt: skip
    return out


_ENCODER = msgspec.json.Encoder()


def frame_text(obj: dict[str, Any]) -> str:
    """A frame or an event as the websocket sends it: compact JSON (msgspec: some 10x faster
    than the json module, and NaN would be null)."""
    return _ENCODER.encode(obj).decode()
