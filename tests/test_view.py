"""The 3D view of a session: the rule regions' geometry, what SceneView sends to a connected
viser client (and does not send without one), GUI and drag events turned into commands, and
the app's one-port proxy to a session's viser server.

A "client" here is a plain websocket speaking viser's wire format (tests/test_view_browser.py
drives a real browser): frames are [u64 raw size][u64 zstd size][zstd msgpack][binary buffers].
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import msgspec
import numpy as np
import pytest
import uvicorn
import viser
import zstandard
from fastapi import FastAPI
from hypothesis import given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from app.live.view import (
    FRAME_FILL,
    SceneView,
    framing,
    outer_radius_m,
    project,
    region_mesh,
    region_outline,
    rule_regions,
)
from app.live.viewer import CLIENT_INDEX, viewer_router
from sim.expert import RuleTable, infer

SUBPROTOCOL = f"viser-v{viser.__version__}"
TIMEOUT_S = 10.0


# --- a minimal viser client -----------------------------------------------------------------


def decode_window(raw: bytes) -> list[dict[str, Any]]:
    """The messages of one server -> client frame, numpy arrays as flat numpy arrays."""
    size, compressed = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    inner = msgspec.msgpack.decode(
        zstandard.ZstdDecompressor().decompress(raw[16 : 16 + compressed], size)
    )
    buffers, offset = [], 16 + compressed
    for length in inner["binaryBufferLengths"]:
        offset += (8 - offset % 8) % 8
        buffers.append(raw[offset : offset + length])
        offset += length

    def resolve(value: Any) -> Any:
        if isinstance(value, dict):
            if "__binary_index" in value:
                return np.frombuffer(buffers[value["__binary_index"]], dtype=value["dtype"])
            return {k: resolve(v) for k, v in value.items()}
        if isinstance(value, list):
            return [resolve(v) for v in value]
        return value

    return [resolve(m) for m in inner["messages"]]


def send_message(ws: ClientConnection, message: viser.infra.Message) -> None:
    ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))


class WireClient:
    """Collects every message a viser server sends to one connection. Like a browser, it
    reports its camera first: viser counts a client as connected from then on."""

    def __init__(self, url: str) -> None:
        from viser import _messages as msgs

        self.ws = connect(url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=5)
        camera = msgs.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 5.0), fov=1.0, near=0.01,
            far=100.0, image_height=480, image_width=640, look_at=(0.0, 0.0, 0.0),
            up_direction=(0.0, 0.0, 1.0),
        )  # fmt: skip
        send_message(self.ws, camera)
        self.messages: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for raw in self.ws:
                assert isinstance(raw, bytes)
                with self._lock:
                    self.messages.extend(decode_window(raw))
        except ConnectionClosed:
            pass

    def wait_for(self, predicate: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
        deadline = time.monotonic() + TIMEOUT_S
        seen = 0
        while time.monotonic() < deadline:
            with self._lock:
                batch = self.messages[seen:]
            for m in batch:
                if predicate(m):
                    return m
            seen += len(batch)
            time.sleep(0.01)
        raise AssertionError("the expected message did not arrive")

    def snapshot(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self.messages)

    def close(self) -> None:
        self.ws.close()
        self._thread.join(TIMEOUT_S)


def wait_until(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def is_position(name: str, position: tuple[float, ...]) -> Callable[[dict[str, Any]], bool]:
    return lambda m: (
        m["type"] == "SetPositionMessage"
        and m["name"] == name
        and np.allclose(m["position"], position, atol=1e-6)
    )


def frame(t: float = 1.0, **overrides: Any) -> dict[str, Any]:
    base: dict[str, Any] = {
        "type": "frame",
        "session": "s1",
        "t": t,
        "ugv": {"x": 1.0, "y": 2.0, "yaw": 0.5},
        "uav": {"x": 3.0, "y": 2.5, "z": 1.5},
        "reference": {"x": 2.5, "y": 2.5},
        "e_l": 1.58,
        "e_a": 0.3,
        "rule": {"index": 4, "name": "near-ahead"},
        "state": "running",
    }
    base.update(overrides)
    return base


# --- the rule regions' geometry --------------------------------------------------------------

THRESHOLD_CASES = [
    # (distance thresholds [m], angle thresholds [deg]): Table 1's shape, none, one, many
    ([0.5, 1.5, 3.0], [15.0, 45.0, 90.0]),
    ([], []),
    ([2.0], []),
    ([], [30.0]),
    ([0.2, 0.4, 0.8, 1.6, 3.2, 6.4], [5.0, 10.0, 20.0, 40.0, 80.0, 120.0, 170.0]),
]


@pytest.mark.parametrize(("distances", "angles_deg"), THRESHOLD_CASES)
def test_rings_are_the_distance_thresholds_and_sectors_the_angle_thresholds(
    distances: list[float], angles_deg: list[float]
) -> None:
    angles = [math.radians(a) for a in angles_deg]
    regions = rule_regions(distances, angles)
    n_rows, n_cols = len(distances) + 1, len(angles) + 1
    assert len(regions) == n_rows * n_cols
    radii = [0.0, *distances, outer_radius_m(distances)]
    edges = [0.0, *angles, math.pi]
    for index, region in enumerate(regions):
        assert region.index == index == region.row * n_cols + region.col
        assert (region.r_inner_m, region.r_outer_m) == (radii[region.row], radii[region.row + 1])
        assert (region.angle_lo_rad, region.angle_hi_rad) == (
            edges[region.col],
            edges[region.col + 1],
        )


def test_the_open_outer_ring_is_drawn_to_one_and_a_half_the_last_threshold() -> None:
    assert outer_radius_m([0.5, 3.0]) == pytest.approx(4.5)
    assert outer_radius_m([]) == 6.0


@pytest.mark.parametrize(("distances", "angles_deg"), THRESHOLD_CASES)
def test_a_cell_mesh_covers_its_sector_on_both_sides_of_the_heading(
    distances: list[float], angles_deg: list[float]
) -> None:
    for region in rule_regions(distances, [math.radians(a) for a in angles_deg]):
        vertices, faces = region_mesh(region)
        r = np.hypot(vertices[:, 0], vertices[:, 1])
        bearing = np.arctan2(vertices[:, 1], vertices[:, 0])
        assert r.min() == pytest.approx(region.r_inner_m, abs=1e-5)
        assert r.max() == pytest.approx(region.r_outer_m, abs=1e-5)
        tol = 1e-5
        on_ray = r < tol  # the apex of a cell touching the UGV has no bearing
        assert np.all(on_ray | (np.abs(bearing) >= region.angle_lo_rad - tol))
        assert np.all(on_ray | (np.abs(bearing) <= region.angle_hi_rad + tol))
        assert (bearing > tol).any() and (bearing < -tol).any(), "both sides of the heading"
        assert faces.max() < len(vertices)
        # Every triangle faces up, whichever side it lies on.
        a, b, c = (vertices[faces[:, k]] for k in range(3))
        normal_z = np.cross(b - a, c - a)[:, 2]
        assert np.all(normal_z >= -1e-9)


@pytest.mark.parametrize(("distances", "angles_deg"), THRESHOLD_CASES)
def test_the_outline_has_a_circle_per_threshold_and_a_ray_each_side_per_angle(
    distances: list[float], angles_deg: list[float]
) -> None:
    angles = [math.radians(a) for a in angles_deg]
    segments = region_outline(distances, angles)
    assert segments.shape[1:] == (2, 3)
    ends = segments.reshape(-1, 3)
    radii = np.round(np.hypot(ends[:, 0], ends[:, 1]), 4)
    for r in [*distances, outer_radius_m(distances)]:
        assert np.isclose(radii, r, atol=1e-4).sum() > 10, f"a circle at {r} m"
    rays = segments[np.all(np.isclose(segments[:, 0], 0.0), axis=1)]
    assert len(rays) == 2 * len(angles)
    ray_bearings = sorted(np.arctan2(rays[:, 1, 1], rays[:, 1, 0]))
    assert ray_bearings == pytest.approx(sorted([*angles, *(-a for a in angles)]), abs=1e-5)


@settings(max_examples=60, deadline=None)
@given(
    distances=st.lists(st.floats(0.05, 20.0), max_size=5, unique=True).map(sorted),
    angles=st.lists(st.floats(0.02, 3.1), max_size=5, unique=True).map(sorted),
    r_frac=st.floats(0.0, 0.999),
    bearing=st.floats(-math.pi + 1e-6, math.pi),
)
def test_the_drawn_cell_under_a_point_is_the_rule_the_knowledge_base_matches(
    distances: list[float], angles: list[float], r_frac: float, bearing: float
) -> None:
    # Thresholds too close together make zero-width cells; the kb validates those away.
    if np.any(np.diff([0.0, *distances]) < 1e-3) or np.any(np.diff([0.0, *angles]) < 1e-3):
        return
    e_l = r_frac * outer_radius_m(distances)
    n = (len(distances) + 1) * (len(angles) + 1)
    table = RuleTable(
        distance_thresholds_m=np.array(distances),
        distance_above=np.ones(len(distances), dtype=bool),
        angle_thresholds_rad=np.array(angles),
        angle_above=np.ones(len(angles), dtype=bool),
        gains=np.ones((len(distances) + 1, len(angles) + 1, 6)),
        rule_names=tuple(f"r{k}" for k in range(n)),
    )
    containing = [
        r.index
        for r in rule_regions(distances, angles)
        if r.r_inner_m <= e_l < r.r_outer_m
        # The last column is closed at pi: |e_a| = 180 degrees is straight behind.
        and r.angle_lo_rad <= abs(bearing)
        and (abs(bearing) < r.angle_hi_rad or r.col == len(angles))
    ]
    assert containing == [infer(table, e_l, bearing).rule]


# --- the camera's framing ------------------------------------------------------------------


def look_at_wxyz(position: np.ndarray, look_at: np.ndarray) -> np.ndarray:
    """A camera's orientation built by hand: +z towards look_at, +y down (world -z), +x right."""
    z = (look_at - position) / np.linalg.norm(look_at - position)
    down = np.array([0.0, 0.0, -1.0])
    y = down - z * (down @ z)
    y /= np.linalg.norm(y)
    return viser.transforms.SO3.from_matrix(np.stack([np.cross(y, z), y, z], axis=1)).wxyz


def test_a_point_on_the_view_axis_projects_to_the_centre_and_one_to_the_right_to_plus_x() -> None:
    position, look_at = np.array([-5.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0])
    wxyz = look_at_wxyz(position, look_at)
    assert project(look_at, position, wxyz, 1.0, 1.5) == pytest.approx((0.0, 0.0, 5.0))
    # Looking along +x with +z up, the world's -y is to the right and +z up (image y < 0).
    x, y, _ = project((0.0, -1.0, 0.5), position, wxyz, 1.0, 1.5)
    assert x == pytest.approx(1.0 / 5.0 / (math.tan(0.5) * 1.5))
    assert y == pytest.approx(-0.5 / 5.0 / math.tan(0.5))


@settings(max_examples=80, deadline=None)
@given(
    ugv=st.tuples(st.floats(-50, 50), st.floats(-50, 50)),
    offset=st.tuples(st.floats(-12, 12), st.floats(-12, 12)),
    altitude=st.floats(0.0, 5.0),
    fov_deg=st.floats(30.0, 90.0),
    aspect=st.floats(0.5, 2.5),
)
def test_the_framing_keeps_both_robots_inside_the_frame(
    ugv: tuple[float, float],
    offset: tuple[float, float],
    altitude: float,
    fov_deg: float,
    aspect: float,
) -> None:
    uav = (ugv[0] + offset[0], ugv[1] + offset[1], altitude)
    points = [(*ugv, 0.0), uav, (uav[0], uav[1], 0.0)]
    fov = math.radians(fov_deg)
    pose = framing(points, fov, aspect)
    wxyz = look_at_wxyz(np.array(pose.position), np.array(pose.look_at))
    for point in points:
        x, y, depth = project(point, pose.position, wxyz, fov, aspect)
        assert depth > 0
        assert abs(x) < FRAME_FILL + 1e-9 and abs(y) < FRAME_FILL + 1e-9, (point, x, y)


# --- SceneView against a viser client --------------------------------------------------------


class Commands:
    """on_command's calls, thread-safe (viser calls it from its threads)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, dict]] = []
        self._lock = threading.Lock()

    def __call__(self, name: str, args: dict) -> None:
        with self._lock:
            self.calls.append((name, args))

    def named(self, name: str) -> list[dict]:
        with self._lock:
            return [args for n, args in self.calls if n == name]


@pytest.fixture
def commands() -> Commands:
    return Commands()


@pytest.fixture
def view(commands: Commands) -> Iterator[SceneView]:
    v = SceneView("s1", commands)
    v.start()
    v.set_rules([0.5, 1.5, 3.0], [15.0, 45.0, 90.0])
    yield v
    v.stop()


@pytest.fixture
def client(view: SceneView) -> Iterator[WireClient]:
    c = WireClient(f"ws://127.0.0.1:{view.port}")
    wait_until(lambda: view.has_clients, "the client to be registered")
    yield c
    c.close()


def test_a_view_starts_and_stops_without_printing_viser_s_banner_and_rich_still_prints_after(
    commands: Commands, capsys: pytest.CaptureFixture[str]
) -> None:
    import rich

    v = SceneView("quiet", commands)
    try:
        port = v.start()
    finally:
        v.stop()
    out = capsys.readouterr().out
    assert str(port) not in out and "Websocket" not in out and "stopped" not in out, out
    rich.print("after the start")  # the console is quiet only while a server starts or stops
    assert "after the start" in capsys.readouterr().out


def test_start_returns_the_port_of_a_running_viser_server(view: SceneView) -> None:
    assert view.port > 0
    assert httpx.get(f"http://127.0.0.1:{view.port}/").status_code == 200
    assert not view.has_clients


def test_scene_updates_are_skipped_while_nobody_watches(view: SceneView) -> None:
    view.update(frame(ugv={"x": 7.0, "y": 7.0, "yaw": 0.0}))
    assert view.lit_rule is None
    late = WireClient(f"ws://127.0.0.1:{view.port}")
    try:
        late.wait_for(lambda m: m["type"] == "GuiMarkdownMessage")  # the replayed scene
        wait_until(lambda: view.has_clients, "the client to be registered")
        assert not any(is_position("/ugv", (7.0, 7.0, 0.0))(m) for m in late.snapshot())
        view.update(frame(ugv={"x": 7.0, "y": 7.0, "yaw": 0.0}))
        late.wait_for(is_position("/ugv", (7.0, 7.0, 0.0)))
    finally:
        late.close()
    wait_until(lambda: not view.has_clients, "the client to be gone")


def test_a_frame_moves_the_ugv_the_uav_and_the_error_vector(
    view: SceneView, client: WireClient
) -> None:
    view.update(frame())
    client.wait_for(is_position("/ugv", (1.0, 2.0, 0.0)))
    client.wait_for(
        lambda m: (
            m["type"] == "SetOrientationMessage"
            and m["name"] == "/ugv"
            and np.allclose(m["wxyz"], (math.cos(0.25), 0, 0, math.sin(0.25)))
        )
    )
    client.wait_for(is_position("/uav", (3.0, 2.5, 1.5)))
    client.wait_for(is_position("/uav/shadow", (0.0, 0.0, -1.5 + 0.005)))
    client.wait_for(is_position("/reference", (2.5, 2.5, 0.05)))
    status = client.wait_for(
        lambda m: m["type"] == "GuiUpdateMessage" and "near-ahead" in str(m["updates"])
    )
    assert "t = 1.0 s" in str(status["updates"])


def test_the_lit_cell_is_the_frames_rule(view: SceneView, client: WireClient) -> None:
    for index in (4, 0, 15, 7):
        view.update(frame(rule={"index": index, "name": f"rule {index}"}))
        assert view.lit_rule == index
        expected, _ = region_mesh(view.regions[index])
        client.wait_for(
            lambda m, expected=expected: (
                m["type"] == "MeshMessage"
                and m["name"] == "/ugv/rules/lit"
                and m["props"]["vertices"].shape == expected.ravel().shape
                and np.allclose(m["props"]["vertices"], expected.ravel())
            )
        )
    view.update(frame(rule={"index": 16, "name": "out of the table"}))
    assert view.lit_rule is None
    client.wait_for(
        lambda m: m["type"] == "RemoveSceneNodeMessage" and m["name"] == "/ugv/rules/lit"
    )


def test_new_thresholds_redraw_the_regions(view: SceneView, client: WireClient) -> None:
    view.update(frame(rule={"index": 4, "name": "x"}))
    assert view.lit_rule == 4
    view.set_rules([1.0, 2.0, 4.0, 8.0], [10.0, 20.0, 40.0, 80.0, 160.0])
    assert len(view.regions) == 5 * 6
    assert view.lit_rule is None, "the old rule's cell is not lit in the new table"
    expected = region_outline([1.0, 2.0, 4.0, 8.0], [math.radians(a) for a in (10, 20, 40, 80)])
    client.wait_for(lambda m: m["type"] == "LineSegmentsMessage" and m["name"].endswith("outline"))
    view.update(frame(rule={"index": 29, "name": "far-behind"}))
    assert view.lit_rule == 29
    assert len(expected) > 0


def test_dragging_the_uav_sends_drag_commands_in_order(
    view: SceneView, client: WireClient, commands: Commands
) -> None:
    from viser import _messages as msgs

    send_message(client.ws, msgs.TransformControlsDragStartMessage(name="/uav"))
    send_message(
        client.ws,
        msgs.TransformControlsUpdateMessage(
            name="/uav", wxyz=(1.0, 0.0, 0.0, 0.0), position=(1.5, -2.0, 0.7)
        ),
    )
    wait_until(lambda: len(commands.named("drag")) >= 2, "the drag to start")
    # While held, frames do not move the UAV away from the hand.
    view.update(frame(uav={"x": 9.0, "y": 9.0, "z": 1.5}))
    send_message(client.ws, msgs.TransformControlsDragEndMessage(name="/uav"))
    wait_until(lambda: len(commands.named("drag")) >= 3, "the drag to end")
    drags = commands.named("drag")
    assert [d["phase"] for d in drags] == ["start", "update", "end"]
    assert drags[1] == {"x": 1.5, "y": -2.0, "phase": "update"}
    assert drags[2] == {"x": 1.5, "y": -2.0, "phase": "end"}
    assert not any(is_position("/uav", (9.0, 9.0, 1.5))(m) for m in client.snapshot())
    view.update(frame(uav={"x": 9.0, "y": 9.0, "z": 1.5}))
    client.wait_for(is_position("/uav", (9.0, 9.0, 1.5)))


def _gui_uuid(client: WireClient, label: str) -> str:
    message = client.wait_for(
        lambda m: m["type"].startswith("Gui") and m.get("props", {}).get("label") == label
    )
    return str(message["uuid"])


def test_the_panel_keeps_no_session_controls_the_page_has(client: WireClient) -> None:
    # The page's bar starts, pauses, resets and sets the session: one set of controls.
    client.wait_for(lambda m: m["type"] == "GuiCheckboxMessage" and m["props"]["label"] == "Follow")
    labels = {m.get("props", {}).get("label") for m in client.snapshot()}
    assert {"Follow", "Fit"} <= labels
    assert not labels & {"Start", "Pause", "Reset", "Speed (x real time)", "Scenario", "Controller"}


def test_follow_is_on_by_default_and_the_checkbox_frees_the_camera(
    view: SceneView, client: WireClient, commands: Commands
) -> None:
    from viser import _messages as msgs

    assert view.follow
    send_message(client.ws, msgs.GuiUpdateMessage(_gui_uuid(client, "Follow"), {"value": False}))
    wait_until(lambda: not view.follow, "Follow off")
    seen = len(client.snapshot())
    view.update(frame(ugv={"x": 20.0, "y": 20.0, "yaw": 0.0}))
    client.wait_for(is_position("/ugv", (20.0, 20.0, 0.0)))
    time.sleep(0.2)
    assert not [m for m in client.snapshot()[seen:] if m["type"].startswith("SetCamera")]
    assert commands.calls == []  # the camera is the view's own business


def test_a_following_camera_looks_at_the_middle_of_the_two_robots(
    view: SceneView, client: WireClient
) -> None:
    view.update(frame(ugv={"x": 10.0, "y": -4.0, "yaw": 0.0}, uav={"x": 12.0, "y": -3.0, "z": 1.5}))
    # The first framing of a browser is a snap: the centre of the robots' bounding box.
    client.wait_for(
        lambda m: (
            m["type"] == "SetCameraLookAtMessage"
            and np.allclose(m["look_at"], (11.0, -3.5, 0.75), atol=1e-6)
        )
    )


# --- the one-port proxy ----------------------------------------------------------------------


class AppServer:
    """A real uvicorn server for one FastAPI app, on a free port, in a thread."""

    def __init__(self, app: FastAPI) -> None:
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        self.port = sock.getsockname()[1]
        sock.close()
        config = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> AppServer:
        self.thread.start()
        wait_until(lambda: self.server.started, "uvicorn to start")
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(TIMEOUT_S)


@pytest.fixture
def app_server(view: SceneView) -> Iterator[AppServer]:
    app = FastAPI()
    app.include_router(viewer_router(lambda sid: view if sid == "s1" else None))
    with AppServer(app) as server:
        yield server


def test_the_page_is_visers_client_and_an_unknown_session_is_404(app_server: AppServer) -> None:
    base = f"http://127.0.0.1:{app_server.port}"
    page = httpx.get(f"{base}/viser/s1/")
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert page.content == CLIENT_INDEX.read_bytes()
    assert httpx.get(f"{base}/viser/s1", follow_redirects=True).content == page.content
    missing = httpx.get(f"{base}/viser/nope/")
    assert missing.status_code == 404
    assert missing.json()["detail"] == "no session 'nope'"


def test_the_websocket_is_proxied_with_visers_subprotocol_both_ways(
    view: SceneView, app_server: AppServer, commands: Commands
) -> None:
    from viser import _messages as msgs

    proxied = WireClient(f"ws://127.0.0.1:{app_server.port}/viser/s1")
    try:
        assert proxied.ws.subprotocol == SUBPROTOCOL
        wait_until(lambda: view.has_clients, "the proxied client to reach viser")
        view.update(frame())
        proxied.wait_for(is_position("/ugv", (1.0, 2.0, 0.0)))
        send_message(
            proxied.ws, msgs.GuiUpdateMessage(_gui_uuid(proxied, "Follow"), {"value": False})
        )
        wait_until(lambda: not view.follow, "the click through the proxy")
    finally:
        proxied.close()
    wait_until(lambda: not view.has_clients, "the browser's close to reach viser")


def test_a_stopped_view_closes_the_browsers_websocket(
    view: SceneView, app_server: AppServer
) -> None:
    proxied = WireClient(f"ws://127.0.0.1:{app_server.port}/viser/s1")
    wait_until(lambda: view.has_clients, "the proxied client to reach viser")
    view.stop()
    proxied._thread.join(TIMEOUT_S)
    assert not proxied._thread.is_alive(), "the proxy closed the browser's side"
    assert proxied.ws.close_code is not None


def test_a_websocket_to_an_unknown_session_is_refused(app_server: AppServer) -> None:
    with pytest.raises(InvalidStatus):
        connect(f"ws://127.0.0.1:{app_server.port}/viser/nope", subprotocols=[SUBPROTOCOL])


def test_the_proxy_does_not_pass_on_requests_for_a_share_tunnel(
    view: SceneView, app_server: AppServer, commands: Commands, monkeypatch: pytest.MonkeyPatch
) -> None:
    from viser import _messages as msgs

    shares: list[object] = []
    monkeypatch.setattr(viser.ViserServer, "request_share_url", lambda *a, **k: shares.append(a))
    direct = WireClient(f"ws://127.0.0.1:{view.port}")
    try:
        send_message(direct.ws, msgs.ShareUrlRequest())
        wait_until(lambda: bool(shares), "viser itself to act on a share request")
    finally:
        direct.close()
    shares.clear()
    proxied = WireClient(f"ws://127.0.0.1:{app_server.port}/viser/s1")
    try:
        send_message(proxied.ws, msgs.ShareUrlRequest())
        send_message(
            proxied.ws, msgs.GuiUpdateMessage(_gui_uuid(proxied, "Follow"), {"value": False})
        )
        wait_until(lambda: not view.follow, "the click after the request")
        time.sleep(0.2)  # the share request, had it passed, would run on viser's thread pool
        assert shares == []
    finally:
        proxied.close()


def test_settings_changed_elsewhere_show_in_the_panels_status_without_a_command(
    view: SceneView, client: WireClient, commands: Commands
) -> None:
    view.update(frame())
    view.show_settings(speed=3.0, scenario="lateral", controller="pid")
    client.wait_for(
        lambda m: (
            m["type"] == "GuiUpdateMessage"
            and "scenario=lateral · controller=pid · speed=3x" in str(m["updates"])
        )
    )
    assert commands.calls == []


def test_a_browser_that_connects_asks_for_a_frame(view: SceneView) -> None:
    assert not view.wants_frame
    late = WireClient(f"ws://127.0.0.1:{view.port}")
    try:
        wait_until(lambda: view.wants_frame, "the new browser to ask for a frame")
        view.update(frame(state="paused"))
        assert not view.wants_frame
        late.wait_for(
            lambda m: m["type"] == "GuiUpdateMessage" and "**paused**" in str(m["updates"])
        )
    finally:
        late.close()


def test_a_restarted_view_serves_its_scene_again(view: SceneView) -> None:
    view.stop()
    view.stop()  # stopping twice is harmless
    view.update(frame())  # and a frame for a stopped view is dropped
    assert view.start() == view.port
    again = WireClient(f"ws://127.0.0.1:{view.port}")
    try:
        wait_until(lambda: view.has_clients, "the client to be registered")
        view.update(frame(uav={"x": 3.0, "y": 2.5, "z": 1.5}))
        again.wait_for(is_position("/uav/shadow", (0.0, 0.0, -1.5 + 0.005)))
    finally:
        again.close()
