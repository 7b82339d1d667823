"""The node's parameters in one table: name, default, meaning. Each is a ROS parameter of
`expertpid_tracker` (settable with `--ros-args -p NAME:=VALUE` or a `--params-file`); the
controller's and the vehicle's are the run options' own (`app.options.RunOptions`: the same
names, defaults and bounds as `expertpid run`), the rest the node's. `node_settings` checks a
set of values and says `name: reason` for each wrong one; `params_file` writes the YAML that
`expertpid export --format ros2-params` gives (the knowledge base inside, as `kb_json`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import yaml
from pydantic import ValidationError

from app.options import RunOptions
from sim.scenarios import RunSpec
from sim.vehicle import VehicleParams

NODE_NAME = "expertpid_tracker"
_VEHICLE = VehicleParams()


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str


_NODE_PARAMS = (
    Param("uav_pose_topic", "/uav/pose", "the UAV's pose, geometry_msgs/PoseStamped"),
    Param("uav_odom_topic", "", "if set: the UAV's pose from this nav_msgs/Odometry instead"),
    Param("ugv_pose_topic", "/ugv/pose", "the UGV's pose, geometry_msgs/PoseStamped"),
    Param("ugv_odom_topic", "", "if set: the UGV's pose from this nav_msgs/Odometry instead"),
    Param("cmd_vel_topic", "/cmd_vel", "the commands, geometry_msgs/Twist (linear.x m/s, "
          "angular.z rad/s)"),
    Param("state_topic", "~/state", "the tracker's state, diagnostic_msgs/DiagnosticArray"),
    Param("control_rate_hz", 50.0, "commands per second (the control period is 1/rate)"),
    Param("stale_after_s", 0.2, "a pose older than this gives a zero Twist"),
    Param("state_rate_hz", 2.0, "state messages per second (and one at each change)"),
    Param("deterministic", False, "step once per UGV pose received instead of on a timer, "
          "with the UAV at the UGV pose's stamp (tests, replay)"),
    Param("uav", "", "mavlink:CONNECTION: the UAV's position from MAVLink instead of a topic"),
    Param("mavlink_timeout_s", 10.0, "time to wait for the first MAVLink message"),
    Param("kb_json", "", "the knowledge base, a JSON document (expertpid export writes it)"),
    Param("kb_label", "", "what the knowledge base is called in the state"),
    Param("record", "", "write a ROS 2 bag (MCAP) of the poses, commands and state here"),
    Param("record_max_mb", 1024.0, "the recording stops growing at this size"),
)  # fmt: skip

CONTROLLER_FIELDS = ("controller", "offset", "smoothing", "distance_band_m", "angle_band_deg",
                     "window_s", "arrival_radius_m", "pid_gains", "command_scale",
                     "speed_max_m_s", "turn_rate_max_rad_s")  # fmt: skip
"""RunOptions' fields that are node parameters of the same name."""

_WHEEL_PARAMS = (
    Param("wheel_radius_m", _VEHICLE.wheel_radius_m, "wheel radius (the wheel-speed limit)"),
    Param("track_m", _VEHICLE.track_m, "distance between the drive wheels"),
    Param("wheel_speed_max_rad_s", _VEHICLE.wheel_speed_max_rad_s, "wheel-speed limit"),
)


def _run_option_params() -> tuple[Param, ...]:
    out = []
    for name in CONTROLLER_FIELDS:
        info = RunOptions.model_fields[name]
        default = info.default
        if isinstance(default, tuple):
            default = [float(v) for v in default]
        out.append(Param(name, default, info.description or ""))
    return tuple(out)


PARAMS: tuple[Param, ...] = _NODE_PARAMS + _run_option_params() + _WHEEL_PARAMS
DEFAULTS: dict[str, Any] = {p.name: p.default for p in PARAMS}

MAX_RATE_HZ = 1000.0
MIN_RATE_HZ = 1.0
MAX_STALE_S = 60.0


class SettingsError(ValueError):
    """Parameters that do not fit: one `name: reason` per problem."""

    def __init__(self, problems: list[str]) -> None:
        super().__init__("; ".join(problems))
        self.problems = problems


@dataclass(frozen=True)
class NodeSettings:
    """The node's checked parameters: its own, and the RunSpec of its controller."""

    values: dict[str, Any]
    spec: RunSpec

    def __getattr__(self, name: str) -> Any:
        try:
            return self.values[name]
        except KeyError:
            raise AttributeError(name) from None


def _in(problems: list[str], name: str, v: float, low: float, high: float, open_low: bool) -> None:
    ok = math.isfinite(v) and (v > low if open_low else v >= low) and v <= high
    if not ok:
        lo = "(" if open_low else "["
        problems.append(f"{name}: must be in {lo}{low:g}, {high:g}] (got {v!r})")


def node_settings(values: dict[str, Any]) -> NodeSettings:
    """Check a full set of parameter values (DEFAULTS' keys); SettingsError else."""
    problems: list[str] = []
    v = {**DEFAULTS, **values}
    _in(problems, "control_rate_hz", float(v["control_rate_hz"]), MIN_RATE_HZ, MAX_RATE_HZ, False)
    _in(problems, "stale_after_s", float(v["stale_after_s"]), 0.0, MAX_STALE_S, True)
    _in(problems, "state_rate_hz", float(v["state_rate_hz"]), 0.0, 100.0, True)
    _in(problems, "mavlink_timeout_s", float(v["mavlink_timeout_s"]), 0.0, 600.0, True)
    _in(problems, "record_max_mb", float(v["record_max_mb"]), 0.0, 1e6, True)
    uav = str(v["uav"])
    if uav and not uav.startswith("mavlink:"):
        problems.append(f"uav: {uav!r} is not mavlink:CONNECTION (empty: the uav topic)")
    if uav and v["deterministic"]:
        problems.append("deterministic: steps at the UAV pose's stamps, so the UAV comes from "
                        "a topic (not uav:=mavlink:...)")  # fmt: skip
    for name in ("uav_pose_topic", "ugv_pose_topic", "cmd_vel_topic", "state_topic"):
        if not str(v[name]):
            problems.append(f"{name}: must name a topic")
    fields = {name: v[name] for name in CONTROLLER_FIELDS}
    for name in ("offset", "pid_gains"):
        fields[name] = tuple(fields[name])
    rate = float(v["control_rate_hz"])
    spec = None
    try:
        options = RunOptions.model_validate({**fields, "dt_s": 1.0 / rate if rate > 0 else 1.0})
        spec = options.to_run_spec()
    except ValidationError as exc:
        for err in exc.errors():
            loc = ".".join(str(p) for p in err.get("loc", ())) or "(parameters)"
            msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
            problems.append(f"{loc}: {msg}")
    if spec is not None:
        try:
            vehicle = dataclasses.replace(
                spec.vehicle, wheel_radius_m=float(v["wheel_radius_m"]),
                track_m=float(v["track_m"]),
                wheel_speed_max_rad_s=float(v["wheel_speed_max_rad_s"]),
            )  # fmt: skip
            vehicle.validate()
            spec = dataclasses.replace(spec, vehicle=vehicle)
        except ValueError as exc:
            problems.append(str(exc).removeprefix("vehicle."))
    if problems:
        raise SettingsError(problems)
    assert spec is not None
    return NodeSettings(v, spec)


def params_file(values: dict[str, Any], node_name: str = NODE_NAME) -> str:
    """A ROS 2 parameter file (YAML) with every parameter: `values` over the defaults."""
    params = {}
    for p in PARAMS:
        value = values.get(p.name, p.default)
        if isinstance(p.default, float):
            value = float(value)
        elif isinstance(p.default, list):
            value = [float(x) for x in value]
        params[p.name] = value
    header = (
        f"# ROS 2 parameters of {node_name} (expertpid ros2 --ros-args --params-file FILE).\n"
        "# Every parameter is listed with its value; see docs/ros2.md for each.\n"
    )
    body = yaml.safe_dump({node_name: {"ros__parameters": params}}, sort_keys=False,
                          allow_unicode=True, width=100)  # fmt: skip
    return header + body
