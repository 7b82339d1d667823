"""One browser session's 3D view: a viser server of its own showing the UGV chasing the UAV.

`SceneView` owns one `viser.ViserServer` (its own port, thread and event loop) and the scene
nodes in it: a ground grid, the UGV (a two-wheel robot with a caster, its heading arrow), the UAV
(a quadrotor at its altitude, a line down to its ground projection, draggable with viser's
transform controls), trails of both over the last `TRAIL_WINDOW_S`, the tracking-error vector,
and around the UGV the knowledge base's rule regions with the active cell lit. The camera
follows the chase: it frames the UGV and the UAV (`framing`) and moves with them while "Follow"
is on (the default); "Fit" re-frames once. The GUI panel floats minimized in a corner and holds
only what the page does not (the status, the camera's controls): the page's bar starts, pauses
and sets the session. Dragging the UAV is an `on_command("drag", ...)` call; the simulation loop
feeds `update(frame)`. A browser that connects asks for a frame (`wants_frame`), so that a
paused session's view shows where it stands without anyone moving the mouse.

The geometry of the rule regions is plain functions over the thresholds (`rule_regions`,
`region_mesh`, `region_outline`), drawn in the UGV's frame: x ahead, y to the left, metres.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import rich
import viser

__all__ = [
    "FOLLOW_DIRECTION",
    "SPEED_MAX",
    "SPEED_MIN",
    "CameraPose",
    "RuleRegion",
    "SceneView",
    "framing",
    "outer_radius_m",
    "project",
    "region_mesh",
    "region_outline",
    "rule_regions",
]

SPEED_MIN, SPEED_MAX = 0.1, 10.0
"""Real-time factors a session runs at (the page's speed field; shown in the panel's status)."""
TRAIL_WINDOW_S = 20.0
"""Trails show the last this many simulated seconds."""
TRAIL_MIN_STEP_M = 0.02
"""A trail point closer than this to the previous one is not kept."""
TRAIL_MAX_POINTS = 400
SLOW_UPDATE_PERIOD_S = 0.1
"""Trails and the status text (the bulky part) are re-sent at most this often, wall clock."""

FOLLOW_DIRECTION = (-0.42, -0.62, 0.66)
"""From the framed point towards the camera (normalised in `framing`): behind, left, above."""
FRAME_MARGIN_M = 1.5
"""Room kept around the two robots in the frame."""
FRAME_MIN_DISTANCE_M = 5.0
"""The camera comes no closer than this to the framed point."""
FRAME_FILL = 0.7
"""The framed sphere spans this share of the frame's narrower side."""
CAMERA_PERIOD_S = 0.2
"""A following camera is moved at most this often (wall clock). 5 Hz keeps the robots framed
(the low-pass glides between moves) for a quarter of what moving it at 20 Hz cost: three camera
messages per browser per move, two-thirds of a view's drawing time under py-spy at 20 Hz."""
CAMERA_SMOOTHING_S = 0.35
"""Time constant of the following camera's low-pass (wall clock): it glides, never jumps."""
DEFAULT_FOV_RAD = math.radians(50.0)

_GROUND_Z = 0.005  # [m] rule regions lie just above the grid so they do not flicker against it
_ARC_STEP_RAD = math.radians(5.0)

_UGV_COLOR = (40, 110, 220)
_UAV_COLOR = (220, 60, 40)
_ERROR_COLOR = (240, 160, 0)
_REGION_COLOR = (120, 120, 140)
_LIT_COLOR = (60, 200, 90)


# A browser that left while its camera was being moved: viser warns that the message will
# never be delivered, which is all there is to it (its camera is simply not moved). Once, at
# import: warnings.catch_warnings() around each move would swap the process's filters under
# the other views' threads.
warnings.filterwarnings("ignore", r"Queued a \w+ on a closed connection", UserWarning)

_BANNER_LOCK = threading.Lock()


@contextlib.contextmanager
def _banner_quiet() -> Iterator[None]:
    """viser 1.1.1 prints a banner of its ports on every start and "Server stopped" on every
    stop, verbose or not (rich.print on the global console): quiet while a server starts or
    stops, so that a lesson's log says what happened, not 60 boxes of ports. Nothing else in
    this process prints through rich."""
    console = rich.get_console()
    with _BANNER_LOCK:
        was, console.quiet = console.quiet, True
        try:
            yield
        finally:
            console.quiet = was


@dataclass(frozen=True)
class RuleRegion:
    """One rule's cell, in the UGV's frame: the annulus r_inner_m <= e_l < r_outer_m times the
    two sectors angle_lo_rad <= |bearing from the heading| < angle_hi_rad (left and right)."""

    index: int  # row * n_cols + col, as the knowledge base numbers its rules
    row: int
    col: int
    r_inner_m: float
    r_outer_m: float
    angle_lo_rad: float
    angle_hi_rad: float


def outer_radius_m(distance_thresholds_m: Sequence[float]) -> float:
    """Where the open outermost ring is drawn to: 1.5 x the last threshold, 6 m without any."""
    return 1.5 * float(max(distance_thresholds_m)) if len(distance_thresholds_m) else 6.0


def rule_regions(
    distance_thresholds_m: Sequence[float], angle_thresholds_rad: Sequence[float]
) -> list[RuleRegion]:
    """Every cell of the rule table, in rule order (rows over ascending distance, columns over
    ascending |e_a|); n_rows = len(distance_thresholds_m) + 1, n_cols = len(angle...) + 1."""
    d = sorted(float(v) for v in distance_thresholds_m)
    a = sorted(float(v) for v in angle_thresholds_rad)
    radii = [0.0, *d, outer_radius_m(d)]
    angles = [0.0, *a, math.pi]
    n_cols = len(angles) - 1
    return [
        RuleRegion(
            row * n_cols + col, row, col, radii[row], radii[row + 1], angles[col], angles[col + 1]
        )
        for row in range(len(radii) - 1)
        for col in range(n_cols)
    ]


def _arc(lo_rad: float, hi_rad: float) -> np.ndarray:
    n = max(1, math.ceil((hi_rad - lo_rad) / _ARC_STEP_RAD))
    return np.linspace(lo_rad, hi_rad, n + 1)


def region_mesh(region: RuleRegion) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) covering the region's two sectors, flat at z = 0."""
    vertices: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    for sign in (1.0, -1.0):
        theta = sign * _arc(region.angle_lo_rad, region.angle_hi_rad)
        base = sum(len(v) for v in vertices)
        ring = np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=1)
        vertices.append(np.concatenate([ring * region.r_inner_m, ring * region.r_outer_m]))
        n = len(theta)
        i = np.arange(n - 1)
        inner, outer = base + i, base + n + i
        quads = np.concatenate(
            [np.stack([inner, outer, outer + 1], 1), np.stack([inner, outer + 1, inner + 1], 1)]
        )
        faces.append(quads if sign > 0 else quads[:, ::-1])  # both sides face up (+z)
    return np.concatenate(vertices).astype(np.float32), np.concatenate(faces).astype(np.uint32)


def region_outline(
    distance_thresholds_m: Sequence[float], angle_thresholds_rad: Sequence[float]
) -> np.ndarray:
    """Line segments (N, 2, 3) of the regions' borders: a circle at each distance threshold and
    at the outer radius, and a ray at +-each angle threshold from the UGV to the outer radius."""
    r_out = outer_radius_m(distance_thresholds_m)
    theta = _arc(-math.pi, math.pi)
    circle = np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=1)
    segments = [
        np.stack([circle[:-1] * r, circle[1:] * r], axis=1) for r in [*distance_thresholds_m, r_out]
    ]
    for a in angle_thresholds_rad:
        for sign in (1.0, -1.0):
            tip = [r_out * math.cos(a), sign * r_out * math.sin(a), 0.0]
            segments.append(np.array([[[0.0, 0.0, 0.0], tip]]))
    return np.concatenate(segments).astype(np.float32)


@dataclass(frozen=True)
class CameraPose:
    """Where a camera is and what it looks at (world frame, metres; +z up)."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]


def framing(
    points: Sequence[Sequence[float]],
    fov_rad: float,
    aspect: float,
    direction: Sequence[float] = FOLLOW_DIRECTION,
) -> CameraPose:
    """The camera pose that frames `points` (N x 3): it looks at the centre of their bounding
    box from `direction`, far enough that the sphere around them (plus `FRAME_MARGIN_M`) fills
    `FRAME_FILL` of the frame's narrower side. `fov_rad` is the vertical field of view,
    `aspect` width / height."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    centre = (p.min(axis=0) + p.max(axis=0)) / 2.0
    radius = float(np.linalg.norm(p - centre, axis=1).max()) + FRAME_MARGIN_M
    half_v = fov_rad / 2.0
    half_h = math.atan(math.tan(half_v) * max(aspect, 1e-3))
    half = math.atan(FRAME_FILL * math.tan(min(half_v, half_h)))
    distance = max(FRAME_MIN_DISTANCE_M, radius / math.sin(half))
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    position = centre + d * distance
    return CameraPose(
        (float(position[0]), float(position[1]), float(position[2])),
        (float(centre[0]), float(centre[1]), float(centre[2])),
    )


def project(
    point: Sequence[float],
    position: Sequence[float],
    wxyz: Sequence[float],
    fov_rad: float,
    aspect: float,
) -> tuple[float, float, float]:
    """A world point in a viser camera's normalised image coordinates: (x, y) in [-1, 1] inside
    the frame (x right, y down) and the depth along the view (> 0: in front). viser's cameras
    look along their +z with +y down (OpenCV's convention): P_world = R p_camera + position."""
    w, x, y, z = (float(v) for v in wxyz)
    rotation = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    cam = rotation.T @ (np.asarray(point, np.float64) - np.asarray(position, np.float64))
    t = math.tan(fov_rad / 2.0)
    return float(cam[0] / cam[2] / (t * aspect)), float(cam[1] / cam[2] / t), float(cam[2])


def _yaw_wxyz(yaw_rad: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2))


_WHEEL_WXYZ = (math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)  # cylinder axis z -> y


class _Trail:
    """The last `TRAIL_WINDOW_S` of one body's positions, thinned to `TRAIL_MIN_STEP_M`."""

    def __init__(self) -> None:
        self._points: deque[tuple[float, float, float, float]] = deque(maxlen=TRAIL_MAX_POINTS)

    def add(self, t_s: float, x: float, y: float, z: float) -> None:
        if self._points and t_s < self._points[-1][0]:
            self._points.clear()  # time went back: the simulation was reset
        while self._points and self._points[0][0] < t_s - TRAIL_WINDOW_S:
            self._points.popleft()
        if self._points:
            _, px, py, pz = self._points[-1]
            if math.dist((px, py, pz), (x, y, z)) < TRAIL_MIN_STEP_M:
                return
        self._points.append((t_s, x, y, z))

    def segments(self) -> np.ndarray:
        """(N, 2, 3) segments joining consecutive points; one degenerate segment when empty."""
        p = np.array([q[1:] for q in self._points], dtype=np.float32).reshape(-1, 3)
        if len(p) < 2:
            p = np.zeros((2, 3), np.float32) if len(p) == 0 else np.repeat(p, 2, axis=0)
        return np.stack([p[:-1], p[1:]], axis=1)


class SceneView:
    """The 3D view of one session. `start()` before anything is drawn; `update()` and
    `set_rules()` may be called from any thread; `on_command` is called from viser's threads
    (the drag events from its event loop, to keep their order: it should return quickly)."""

    def __init__(
        self,
        session_id: str,
        on_command: Callable[[str, dict], None],
        *,
        host: str = "127.0.0.1",
    ) -> None:
        self.session_id = session_id
        self._on_command = on_command
        self._host = host
        self._server: viser.ViserServer | None = None
        self._lock = threading.RLock()
        self._distance_thresholds_m: list[float] = []
        self._angle_thresholds_rad: list[float] = []
        self._regions: list[RuleRegion] = []
        self._lit_index: int | None = None
        self._dragging = False
        self._uav_z: float | None = None
        self._trails = {"ugv": _Trail(), "uav": _Trail()}
        self._last_slow_update = -math.inf
        self._last_state: str | None = None
        self._nodes: dict[str, Any] = {}
        self._gui: dict[str, Any] = {}
        self._settings_text = ""
        self._last_frame: dict | None = None
        self._wants_frame = False
        self._follow = True
        # client id -> ((look_at, distance), when): where its following camera was last put
        self._framed: dict[int, tuple[tuple[np.ndarray, float], float]] = {}
        self._last_camera_move = -math.inf

    # -- lifecycle -------------------------------------------------------------------------

    def start(self) -> int:
        """Start this session's viser server on a free port of `host`; returns the port."""
        with self._lock:
            if self._server is None:
                # A restarted view draws everything anew on its new server.
                self._uav_z, self._last_state, self._dragging = None, None, False
                self._last_slow_update = -math.inf
                self._framed.clear()
                with _banner_quiet():
                    self._server = viser.ViserServer(
                        host=self._host, port=0, label=f"session {self.session_id}", verbose=False
                    )
                self._build_scene(self._server)
                self._build_gui(self._server)
                self._draw_rules()
                self._server.on_client_connect(self._on_client_connect)
                if self._last_frame is not None:
                    self._frame_initial_camera(self._last_frame)
            return self._server.get_port()

    def stop(self) -> None:
        # Under the lock: an update() in flight finishes first, none starts on a stopped server.
        with self._lock:
            server, self._server = self._server, None
            if server is not None:
                with _banner_quiet():
                    server.stop()

    @property
    def running(self) -> bool:
        """Whether its viser server is serving (between start() and stop())."""
        return self._server is not None

    @property
    def uploads_buffered(self) -> int:
        """Uploads viser holds in its buffer now (parts received, not yet complete)."""
        server = self._server
        return 0 if server is None else len(server.gui._current_file_upload_states)

    @property
    def has_clients(self) -> bool:
        """Whether a browser is connected to this session's scene (viser counts one from its
        first camera report, a moment after its websocket opens)."""
        server = self._server
        return server is not None and len(server.get_clients()) > 0

    @property
    def port(self) -> int:
        if self._server is None:
            raise RuntimeError(f"the view of session {self.session_id!r} is not started")
        return self._server.get_port()

    @property
    def wants_frame(self) -> bool:
        """Whether a browser connected since the last frame shown: the simulation should send
        one now, even if its session is paused and nothing changed."""
        return self._wants_frame

    @property
    def follow(self) -> bool:
        """Whether the camera follows the robots (the panel's "Follow" checkbox)."""
        return self._follow

    def camera_states(self) -> list[dict[str, Any]]:
        """Each connected browser's camera as it last reported it (world frame): position,
        wxyz, look_at, fov_rad (vertical), aspect (width / height). For tests and tools."""
        server = self._server
        out: list[dict[str, Any]] = []
        if server is None:
            return out
        for client in server.get_clients().values():
            cam = client.camera
            if cam.update_timestamp == 0.0:
                continue
            out.append(
                {
                    "position": [float(v) for v in cam.position],
                    "wxyz": [float(v) for v in cam.wxyz],
                    "look_at": [float(v) for v in cam.look_at],
                    "fov_rad": float(cam.fov),
                    "aspect": float(cam.aspect),
                }
            )
        return out

    def fit(self) -> None:
        """Frame the robots in every browser's view now (the panel's "Fit" button)."""
        with self._lock:
            frame = self._last_frame
            server = self._server
            if frame is None or server is None:
                return
            for client in server.get_clients().values():
                self._move_camera(client, frame, snap=True)

    @property
    def lit_rule(self) -> int | None:
        """Index of the rule region drawn lit, None when none is (no frame yet, out of range)."""
        return self._lit_index

    @property
    def regions(self) -> list[RuleRegion]:
        """The rule regions drawn now, in rule order."""
        return list(self._regions)

    # -- what the simulation feeds ---------------------------------------------------------

    def set_rules(
        self, distance_thresholds_m: list[float], angle_thresholds_deg: list[float]
    ) -> None:
        """Draw the rule regions of a knowledge base with these thresholds (metres of e_l,
        degrees of |e_a|, any number of each)."""
        with self._lock:
            self._distance_thresholds_m = sorted(float(v) for v in distance_thresholds_m)
            self._angle_thresholds_rad = sorted(math.radians(v) for v in angle_thresholds_deg)
            self._regions = rule_regions(self._distance_thresholds_m, self._angle_thresholds_rad)
            self._lit_index = None
            self._draw_rules()

    def update(self, frame: dict) -> None:
        """Show one telemetry frame (the live loop's "frame" message); nothing without clients
        (the frame is kept, to frame the camera of the next browser that connects)."""
        with self._lock:
            self._last_frame = frame
            server = self._server
            if server is None:
                return
            clients = server.get_clients()
            if not clients:
                return
            self._wants_frame = False
            with server.atomic():
                self._show(frame)
            now = time.monotonic()
            if self._follow and now - self._last_camera_move >= CAMERA_PERIOD_S:
                self._last_camera_move = now
                for client in clients.values():
                    self._move_camera(client, frame, snap=False)

    # -- the camera ------------------------------------------------------------------------

    @staticmethod
    def _framed_points(frame: dict) -> list[tuple[float, float, float]]:
        ugv, uav = frame["ugv"], frame["uav"]
        ax, ay, az = float(uav["x"]), float(uav["y"]), float(uav.get("z", 0.0))
        return [(float(ugv["x"]), float(ugv["y"]), 0.0), (ax, ay, az), (ax, ay, 0.0)]

    def _move_camera(self, client: Any, frame: dict, *, snap: bool) -> None:
        """Point one browser's camera at the robots: at once (`snap`), or a low-passed step
        towards the framing, so that a following camera glides."""
        cam = client.camera
        known = cam.update_timestamp != 0.0 and cam.fov > 0 and cam.image_height > 0
        fov = float(cam.fov) if known else DEFAULT_FOV_RAD
        aspect = float(cam.aspect) if known else 1.0
        pose = framing(self._framed_points(frame), fov, aspect)
        target = np.array(pose.look_at)
        distance = float(np.linalg.norm(np.subtract(pose.position, pose.look_at)))
        now = time.monotonic()
        previous = self._framed.get(client.client_id)
        if not snap and previous is not None:
            (look_at, dist), then = previous[0], previous[1]
            a = 1.0 - math.exp(-max(0.0, now - then) / CAMERA_SMOOTHING_S)
            target = look_at + a * (target - look_at)
            distance = dist + a * (distance - dist)
        self._framed[client.client_id] = ((target, distance), now)
        d = np.asarray(FOLLOW_DIRECTION, np.float64)
        position = target + d / np.linalg.norm(d) * distance
        with client.atomic():
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position = tuple(position)
            cam.look_at = tuple(target)

    def _frame_initial_camera(self, frame: dict) -> None:
        server = self._server
        if server is None:
            return
        pose = framing(self._framed_points(frame), DEFAULT_FOV_RAD, 1.0)
        server.initial_camera.position = pose.position
        server.initial_camera.look_at = pose.look_at

    def _on_client_connect(self, client: Any) -> None:
        # A new browser: frame it on what is known, and ask the simulation for a frame.
        with self._lock:
            self._wants_frame = True
            frame = self._last_frame
            if frame is not None and self._server is not None:
                self._frame_initial_camera(frame)
                try:
                    self._move_camera(client, frame, snap=True)
                except Exception:  # a browser gone already: its next connection is framed
                    self._framed.pop(client.client_id, None)

    def _show(self, frame: dict) -> None:
        t = float(frame.get("t", 0.0))
        ugv, uav = frame["ugv"], frame["uav"]
        ux, uy, yaw = float(ugv["x"]), float(ugv["y"]), float(ugv["yaw"])
        ax, ay, az = float(uav["x"]), float(uav["y"]), float(uav.get("z", 0.0))
        n = self._nodes
        n["ugv"].position = (ux, uy, 0.0)
        n["ugv"].wxyz = _yaw_wxyz(yaw)
        if not self._dragging:
            n["uav"].position = (ax, ay, az)
        if az != self._uav_z:
            self._uav_z = az
            n["uav_drop"].points = np.array([[[0, 0, 0], [0, 0, -az]]], np.float32)
            n["uav_shadow"].position = (0.0, 0.0, -az + _GROUND_Z)
        ref = frame.get("reference") or {"x": ax, "y": ay}
        rx, ry = float(ref["x"]), float(ref["y"])
        n["reference"].position = (rx, ry, 0.05)
        n["error"].points = np.array([[[ux, uy, 0.05], [rx, ry, 0.05]]], np.float32)
        self._trails["ugv"].add(t, ux, uy, 0.02)
        self._trails["uav"].add(t, ax, ay, az)
        rule = frame.get("rule") or {}
        self._light(rule.get("index"))
        state = str(frame.get("state", ""))
        state_changed, self._last_state = state != self._last_state, state
        now = time.monotonic()
        # A change of state is shown at once (a paused loop may send no more frames).
        if state_changed or now - self._last_slow_update >= SLOW_UPDATE_PERIOD_S:
            self._last_slow_update = now
            n["ugv_trail"].points = self._trails["ugv"].segments()
            n["uav_trail"].points = self._trails["uav"].segments()
            self._gui["status"].content = _status_text(frame, self._settings_text)

    def show_settings(
        self,
        *,
        speed: float | None = None,
        scenario: str | None = None,
        controller: str | None = None,
    ) -> None:
        """Show the session's settings in the panel's status line (they are set on the page's
        bar, or over REST); this calls no on_command. A CSV scenario is named as it is."""
        if self._server is None:
            return
        with self._lock:
            parts = dict(
                item.split("=", 1) for item in self._settings_text.split(" · ") if "=" in item
            )
            if scenario is not None:
                parts["scenario"] = str(scenario)
            if controller is not None:
                parts["controller"] = str(controller)
            if speed is not None:
                parts["speed"] = f"{_speed(speed):g}x"
            self._settings_text = " · ".join(f"{k}={v}" for k, v in parts.items())
            if self._last_frame is not None:
                self._gui["status"].content = _status_text(self._last_frame, self._settings_text)

    # -- drawing ---------------------------------------------------------------------------

    def _build_scene(self, server: viser.ViserServer) -> None:
        scene, n = server.scene, self._nodes
        server.initial_camera.position = (-2.5, -3.5, 3.0)
        server.initial_camera.look_at = (0.0, 0.0, 0.0)
        scene.add_grid("/grid", width=40.0, height=40.0, cell_size=0.5, section_size=5.0)

        # The UGV: body, two drive wheels on its axle, a caster ahead, an arrow along +x.
        n["ugv"] = scene.add_frame("/ugv", show_axes=False)
        scene.add_box(
            "/ugv/body", dimensions=(0.40, 0.30, 0.12), color=_UGV_COLOR, position=(0.0, 0.0, 0.10)
        )
        for side, y in (("left", 0.19), ("right", -0.19)):
            scene.add_cylinder(
                f"/ugv/wheel_{side}",
                radius=0.08,
                height=0.05,
                color=(30, 30, 30),
                wxyz=_WHEEL_WXYZ,
                position=(-0.08, y, 0.08),
            )
        scene.add_icosphere(
            "/ugv/caster", radius=0.04, color=(30, 30, 30), position=(0.15, 0.0, 0.04)
        )
        scene.add_arrows(
            "/ugv/heading",
            np.array([[[0.0, 0.0, 0.2], [0.6, 0.0, 0.2]]]),
            _UGV_COLOR,
            shaft_radius=0.015,
            head_radius=0.04,
            head_length=0.1,
        )

        # The UAV: a quadrotor held by transform controls (drag on the ground plane only).
        uav = scene.add_transform_controls(
            "/uav",
            scale=0.8,
            active_axes=(True, True, False),
            disable_rotations=True,
            depth_test=False,
            position=(0.0, 0.0, 1.0),
        )
        uav.on_update(self._on_uav_drag)
        n["uav"] = uav
        scene.add_box("/uav/hub", dimensions=(0.14, 0.14, 0.05), color=_UAV_COLOR)
        for k, angle in enumerate((math.pi / 4, 3 * math.pi / 4)):
            scene.add_box(
                f"/uav/arm_{k}",
                dimensions=(0.50, 0.025, 0.02),
                color=(60, 60, 60),
                wxyz=_yaw_wxyz(angle),
            )
        for k in range(4):
            angle = math.pi / 4 + k * math.pi / 2
            scene.add_cylinder(
                f"/uav/rotor_{k}",
                radius=0.09,
                height=0.01,
                color=(90, 90, 90),
                position=(0.25 * math.cos(angle), 0.25 * math.sin(angle), 0.03),
            )
        n["uav_drop"] = scene.add_line_segments(
            "/uav/drop",
            np.array([[[0, 0, 0], [0, 0, -1.0]]], np.float32),
            _UAV_COLOR,
            thickness=2.0,
            thickness_units="screen",
        )
        n["uav_shadow"] = scene.add_cylinder(
            "/uav/shadow",
            radius=0.12,
            height=0.005,
            color=_UAV_COLOR,
            opacity=0.4,
            position=(0.0, 0.0, -1.0 + _GROUND_Z),
        )

        n["reference"] = scene.add_icosphere("/reference", radius=0.05, color=_ERROR_COLOR)
        n["error"] = scene.add_line_segments(
            "/error",
            np.zeros((1, 2, 3), np.float32),
            _ERROR_COLOR,
            thickness=4.0,
            thickness_units="screen",
        )
        for body, color in (("ugv", _UGV_COLOR), ("uav", _UAV_COLOR)):
            n[f"{body}_trail"] = scene.add_line_segments(
                f"/trails/{body}",
                self._trails[body].segments(),
                color,
                thickness=2.0,
                thickness_units="screen",
            )

    def _draw_rules(self) -> None:
        """(Re)draw the rule regions' borders and the lit cell under /ugv/rules."""
        server = self._server
        if server is None:
            return
        with server.atomic():
            server.scene.add_line_segments(
                "/ugv/rules/outline",
                region_outline(self._distance_thresholds_m, self._angle_thresholds_rad)
                + np.array([0.0, 0.0, _GROUND_Z], np.float32),
                _REGION_COLOR,
                thickness=1.5,
                thickness_units="screen",
            )
            self._nodes.pop("lit", None)
            self._lit_index = None
            server.scene.remove_by_name("/ugv/rules/lit")

    def _light(self, index: int | None) -> None:
        """Light the cell of rule `index` (None or out of range: none)."""
        server = self._server
        if server is None:
            return
        if index is not None and not 0 <= index < len(self._regions):
            index = None
        if index == self._lit_index:
            return
        self._lit_index = index
        if index is None:
            self._nodes.pop("lit", None)
            server.scene.remove_by_name("/ugv/rules/lit")
            return
        vertices, faces = region_mesh(self._regions[index])
        # Same name: the new mesh replaces the previously lit cell's.
        self._nodes["lit"] = server.scene.add_mesh_simple(
            "/ugv/rules/lit",
            vertices,
            faces,
            color=_LIT_COLOR,
            opacity=0.45,
            side="double",
            position=(0.0, 0.0, _GROUND_Z),
        )

    # -- GUI -------------------------------------------------------------------------------

    def _build_gui(self, server: viser.ViserServer) -> None:
        gui, g = server.gui, self._gui
        # viser's share button would open a tunnel through its share service: not from here.
        gui.configure_theme(show_share_button=False, control_width="small")
        # The page's bar holds the session's controls; the panel keeps the status and the
        # camera, minimized in the top right corner, where the framing leaves room.
        gui.main_panel.float(x=-8, y=8)
        gui.main_panel.minimize()
        g["status"] = gui.add_markdown("waiting for the simulation")
        follow = gui.add_checkbox(
            "Follow",
            initial_value=True,
            hint="the camera frames the UGV and the UAV as they move; off: orbit freely",
        )
        follow.on_update(lambda _event: self._set_follow(bool(follow.value)))
        fit = gui.add_button("Fit", hint="frame the UGV and the UAV now")
        fit.on_click(lambda _event: self.fit())
        gui.add_markdown("Drag the UAV (red) to move it; the page's bar starts and pauses.")
        g.update(follow=follow, fit=fit)

    def _set_follow(self, on: bool) -> None:
        self._follow = on
        if on:
            self.fit()

    async def _on_uav_drag(self, event: viser.TransformControlsEvent) -> None:
        # async: runs on viser's event loop, so start/update/end reach on_command in order.
        x, y, _z = (float(v) for v in event.target.position)
        self._dragging = event.phase != "end"
        self._command("drag", {"x": x, "y": y, "phase": event.phase})

    def _command(self, name: str, args: dict) -> None:
        self._on_command(name, args)


def _speed(value: float) -> float:
    return min(SPEED_MAX, max(SPEED_MIN, round(float(value), 3)))


def _status_text(frame: dict, settings: str = "") -> str:
    rule = frame.get("rule") or {}
    rule_text = f"rule {rule.get('index')} {rule.get('name', '')}".strip() if rule else "no rule"
    e_l = float(frame.get("e_l", math.nan))
    e_a_deg = math.degrees(float(frame.get("e_a", math.nan)))
    return (
        f"**{frame.get('state', '?')}** · t = {float(frame.get('t', 0.0)):.1f} s  \n"
        f"{rule_text} · e_l = {e_l:.2f} m · e_a = {e_a_deg:.0f}°"
        + (f"  \n{settings}" if settings else "")
    )
