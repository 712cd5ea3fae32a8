"""The viser scene: drag handles pull the arm with k (handle - tcp) in the loop, ports, the build, the GUI.

The session is a real LiveSession driven by calling ``tick()`` here (no loop thread), so every force
and gain can be checked exactly one tick after the scene sent it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from serving import HANG_S, came_true

from app.bench.server import SceneClient, free_port
from app.cmp import CMP
from app.control import GAIN_LIMITS, Gains, Reference, reference_from_cmp
from app.rig import MAX_HANDLE_FORCE_N, tcp_handle_point
from app.robot import Robot
from app.server.protocol import (
    Command,
    ReleaseClient,
    ReleaseHandle,
    SetGains,
    SetHandle,
    SetHandleForce,
    SetSwitches,
)
from app.server.proxy import PROXY_HEADER, PROXY_SECRET
from app.server.runlog import RunStore
from app.server.scene import SceneServer
from app.server.scene.gui import USER_EDIT_HOLD_S
from app.server.scene.handles import HANDLE_STIFFNESS_N_PER_M, client_name
from app.server.scene.meshes import (
    FORCE_ARROW_M_PER_N,
    HAND_LINE_RED_AT_M,
    POSE_DEADBAND_M,
    force_arrow_points,
    hand_line_rgb,
)
from app.server.scene.server import framing_camera
from app.server.session import SNAPSHOT_EVERY_TICKS, LiveSession
from app.server.state import ServerState


@pytest.fixture(scope="module")
def robot_cmp_ref(robot: Robot, learned_cmp: CMP) -> tuple[Robot, CMP, Reference]:
    """The demo's CMP (conftest.learned_cmp, learned once per session) and its reference."""
    return robot, learned_cmp, reference_from_cmp(robot, learned_cmp)


@pytest.fixture()
def session(robot_cmp_ref: tuple[Robot, CMP, Reference], tmp_path: Path) -> Iterator[LiveSession]:
    """A fresh session per test (the reference, the slow part, is shared)."""
    robot, cmp, reference = robot_cmp_ref
    s = LiveSession(robot, cmp, RunStore(tmp_path / "runs"), reference=reference)
    yield s
    s.stop()


@pytest.fixture()
def state(session: LiveSession, tmp_path: Path) -> ServerState:
    return ServerState(data_dir=tmp_path, runs=session.runs, session=session, status="running")


@pytest.fixture()
def sent(session: LiveSession, monkeypatch: pytest.MonkeyPatch) -> list[Command]:
    """Every command submitted to the session (they still reach it)."""
    log: list[Command] = []
    original = session.submit

    def record(command: Command) -> int:
        log.append(command)
        return original(command)

    monkeypatch.setattr(session, "submit", record)
    return log


@contextmanager
def watching(scene: SceneServer, port: int) -> Iterator[None]:
    """A scene client on viser's own port (connected as the main port's proxy connects), reading all it is
    sent, from when viser counts it as a client until the block ends."""
    done = threading.Event()

    async def watch() -> None:
        client = SceneClient(port, origin=None, path="", headers={PROXY_HEADER: PROXY_SECRET})
        await client.connect()
        await client.send_camera()  # what makes viser count it as a client
        while not done.is_set():
            await client.receive(0.1)
        await client.close()

    thread = threading.Thread(target=asyncio.run, args=(watch(),), daemon=True)
    thread.start()
    try:
        assert came_true(lambda: len(scene.server.get_clients()) == 1), "the scene client was not counted"
        yield
    finally:
        done.set()
        thread.join(HANG_S)


def handle_commands(log: list[Command]) -> list[SetHandle | ReleaseHandle | ReleaseClient]:
    return [c for c in log if isinstance(c, SetHandle | ReleaseHandle | ReleaseClient)]


def spring_force(session: LiveSession, client: str, arm: str) -> np.ndarray:
    """What the loop's spring of this client's TCP handle pulled with at the last tick [N]."""
    return session.forces.spring_forces[(client, tcp_handle_point(session.robot, arm)[0])]


def spring_stretch(session: LiveSession, client: str, arm: str) -> np.ndarray:
    """The handle's target minus the TCP the loop computed the last tick's force from [m]."""
    key = (client, tcp_handle_point(session.robot, arm)[0])
    return session.forces.springs[key].target_world_m - session.forces.spring_points[key]


def test_force_arrows_push_into_the_tcp_scaled_and_the_offset_one_is_beside_it() -> None:
    tcp, f = np.array([0.5, -0.2, 0.35]), np.array([30.0, 0.0, 40.0])
    pts = force_arrow_points(tcp, f, 0.01)
    assert pts.shape == (1, 2, 3)
    np.testing.assert_allclose(pts[0, 1], tcp, atol=1e-6)  # the head at the TCP: the handle is on the other side
    np.testing.assert_allclose(pts[0, 1] - pts[0, 0], [0.3, 0.0, 0.4], atol=1e-6)  # 0.01 m/N
    assert np.linalg.norm(force_arrow_points(tcp, np.array([0.0, 20.0, 0.0]))[0, 1] - tcp) < 1e-6
    assert 0.25 <= 20.0 * FORCE_ARROW_M_PER_N <= 0.4  # 20 N: longer than the 0.25 m drag handle
    side = force_arrow_points(tcp, f, 0.01, side_offset_m=0.03)
    shift = side[0, 1] - tcp
    assert abs(np.linalg.norm(shift) - 0.03) < 1e-6 and abs(shift @ f) < 1e-5
    np.testing.assert_allclose(side[0, 1] - side[0, 0], pts[0, 1] - pts[0, 0], atol=1e-6)


def test_hand_line_changes_with_the_relative_error_in_no_gizmo_colour() -> None:
    """Charcoal at zero, magenta from HAND_LINE_RED_AT_M on, and never near a gizmo axis's colour."""
    zero, full = hand_line_rgb(0.0), hand_line_rgb(HAND_LINE_RED_AT_M)
    assert max(zero) < 80 and full[0] > 200 and full[2] > 100 and full[1] < 50
    assert hand_line_rgb(0.5) == full and hand_line_rgb(float("nan")) == full
    gizmo_axes = np.array([(255, 0, 0), (0, 255, 0), (0, 0, 255)], dtype=float)
    for e in np.linspace(0.0, 2 * HAND_LINE_RED_AT_M, 41):
        rgb = np.array(hand_line_rgb(float(e)), dtype=float)
        assert np.min(np.linalg.norm(gizmo_axes - rgb, axis=1)) > 100, (e, rgb)
    half = np.array(hand_line_rgb(HAND_LINE_RED_AT_M / 2), dtype=float)
    for a, b in ((zero, half), (half, full), (zero, full)):  # three colours a viewer tells apart
        assert np.linalg.norm(np.array(a, dtype=float) - np.array(b, dtype=float)) > 100


def test_initial_camera_frames_both_arms(session: LiveSession) -> None:
    """Every body and both TCPs are inside the camera's cone; the left arm is on the left of the screen."""
    snap = session.snapshot()
    points = np.vstack([snap.body_pos[1:], snap.tcp_m])
    position, look_at = framing_camera(points)
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    half_fov = np.deg2rad(75.0) / 2
    for p in points:
        v = p - position
        assert np.arccos(v @ forward / np.linalg.norm(v)) < 0.9 * half_fov
    right = np.cross(forward, (0.0, 0.0, 1.0))
    assert (snap.tcp_m[0] - position) @ right < 0 < (snap.tcp_m[1] - position) @ right  # left on the left
    depths = [(snap.tcp_m[i] - position) @ forward for i in range(2)]
    assert abs(depths[0] - depths[1]) < 0.25 * min(depths)  # both arms at about the same distance


# -- the drag path (callbacks invoked as viser's would, no server needed) --------------------------
def test_drag_pulls_that_arm_with_the_spring_in_the_loop_and_release_removes_it(
    session: LiveSession, state: ServerState, sent: list[Command]
) -> None:
    scene = SceneServer(state, "127.0.0.1", 0)
    tcp = session.snapshot().tcp_m[1].copy()
    handle = tcp + np.array([0.05, -0.02, 0.03])

    scene.handles.on_update(7, "right", handle)

    (cmd,) = handle_commands(sent)
    assert isinstance(cmd, SetHandle) and cmd.client == client_name(7) == "viser-7"
    assert (cmd.body, cmd.point_body_m) == tcp_handle_point(session.robot, "right")
    np.testing.assert_allclose(cmd.target_world_m, handle)
    assert cmd.stiffness_n_per_m == HANDLE_STIFFNESS_N_PER_M
    session.tick()
    # the loop's spring from the TCP of that tick: k (handle - tcp), the force the plant applies
    stretch = spring_stretch(session, "viser-7", "right")
    np.testing.assert_allclose(stretch, handle - tcp, atol=2e-3)  # the TCP moved little since the snapshot
    np.testing.assert_allclose(session.plant.push_force_n("right"), HANDLE_STIFFNESS_N_PER_M * stretch, atol=1e-9)
    np.testing.assert_allclose(session.plant.push_force_n("left"), np.zeros(3))

    scene.handles.on_release(7, "right")
    assert handle_commands(sent)[-1] == ReleaseHandle("viser-7", tcp_handle_point(session.robot, "right")[0])
    session.tick()
    np.testing.assert_allclose(session.plant.push_force_n("right"), np.zeros(3))


def test_far_drag_is_clamped_by_the_loop(session: LiveSession, state: ServerState, sent: list[Command]) -> None:
    scene = SceneServer(state, "127.0.0.1", 0)
    tcp = session.snapshot().tcp_m[0].copy()
    scene.handles.on_update(1, "left", tcp + np.array([1.0, 0.0, 0.0]))  # 200 N asked
    session.tick()
    f = session.plant.push_force_n("left")
    assert np.linalg.norm(f) == pytest.approx(MAX_HANDLE_FORCE_N, rel=1e-9)
    np.testing.assert_allclose(f / np.linalg.norm(f), [1.0, 0.0, 0.0], atol=0.01)
    np.testing.assert_allclose(session.plant.push_force_n("right"), np.zeros(3))


def test_disconnect_releases_only_that_client(session: LiveSession, state: ServerState) -> None:
    scene = SceneServer(state, "127.0.0.1", 0)
    tcp = session.snapshot().tcp_m.copy()
    up = np.array([0.0, 0.0, 0.05])  # 10 N each at k = 200 N/m
    scene.handles.on_update(3, "left", tcp[0] + up)
    scene.handles.on_update(3, "right", tcp[1] + up)
    scene.handles.on_update(4, "left", tcp[0] + up)
    session.tick()
    np.testing.assert_allclose(session.plant.push_force_n("left"), [0.0, 0.0, 20.0], atol=0.5)
    np.testing.assert_allclose(session.plant.push_force_n("right"), [0.0, 0.0, 10.0], atol=0.5)

    scene.handles.on_disconnect(3)
    session.tick()
    np.testing.assert_allclose(session.plant.push_force_n("left"), [0.0, 0.0, 10.0], atol=0.5)
    np.testing.assert_allclose(session.plant.push_force_n("right"), np.zeros(3))
    scene.handles.on_disconnect(4)
    session.tick()
    np.testing.assert_allclose(session.plant.push_force_n("left"), np.zeros(3))


def test_held_handle_is_re_evaluated_by_the_loop_against_the_moving_tcp(
    session: LiveSession, state: ServerState, sent: list[Command]
) -> None:
    scene = SceneServer(state, "127.0.0.1", 0)
    handle = session.snapshot().tcp_m[1] + np.array([0.0, 0.1, 0.0])
    scene.handles.on_update(5, "right", handle)
    session.tick()
    first = spring_force(session, "viser-5", "right").copy()
    for _ in range(20 * SNAPSHOT_EVERY_TICKS):  # the arm follows the pull
        session.tick()
    force = spring_force(session, "viser-5", "right")
    np.testing.assert_allclose(force, HANDLE_STIFFNESS_N_PER_M * spring_stretch(session, "viser-5", "right"), atol=1e-9)
    assert not np.allclose(force, first, atol=1e-3)  # the TCP did move, and the loop followed it
    sends = len(handle_commands(sent))
    scene.handles.refresh(session.snapshot())  # the loop has the spring: nothing is sent again
    assert len(handle_commands(sent)) == sends == 1
    scene.handles.on_release(5, "right")
    scene.handles.refresh(session.snapshot())  # nothing is re-sent after the release
    assert isinstance(handle_commands(sent)[-1], ReleaseHandle)


# -- the server ------------------------------------------------------------------------------------
def test_start_on_a_busy_port_raises_a_clear_error(state: ServerState) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = int(busy.getsockname()[1])
        scene = SceneServer(state, "127.0.0.1", port)
        with pytest.raises(RuntimeError, match=f"port {port} is busy"):
            scene.start()
    assert state.viser_port is None


def test_start_reports_the_port_and_builds_every_body_once_the_session_appears(
    session: LiveSession, state: ServerState
) -> None:
    state.session, state.status = None, "learning"
    port = free_port()
    scene = SceneServer(state, "127.0.0.1", port)
    try:
        assert scene.start() == port
        assert state.viser_port == port
        time.sleep(0.1)
        assert not scene.built and scene.nodes.body_frames == {}  # status only while learning

        state.session, state.status = session, "running"
        assert scene.wait_built(5.0)
        model = session.robot.mj_model
        with_geoms = {model.body(int(b)).name for b in model.geom_bodyid if b != 0}
        assert with_geoms == set(scene.nodes.body_frames)
        assert {"left/link4", "right/payload"} <= set(scene.nodes.body_frames)
        for name, frame in scene.nodes.body_frames.items():
            assert frame.name == f"/robot/{name}"

        for _ in range(300):  # the update thread follows the snapshots (while someone watches)
            session.tick()
        snap = session.snapshot()
        b = model.body("left/link7").id
        frame = scene.nodes.body_frames["left/link7"]
        with watching(scene, port):
            # to within its deadband (a move below it is not sent to the browsers)
            assert came_true(lambda: np.abs(frame.position - snap.body_pos[b]).max() <= POSE_DEADBAND_M)
    finally:
        scene.stop()
    assert state.viser_port is None


@pytest.mark.parametrize(("options", "shadows"), [({}, True), ({"shadows": False}, False)])
def test_a_client_gets_the_default_lights_with_shadows_unless_they_are_off(
    state: ServerState, options: dict[str, bool], shadows: bool
) -> None:
    """Shadows by default; ``serve --no-shadows`` (shadows=False) reaches the browser as lights that cast none."""
    port = free_port()
    scene = SceneServer(state, "127.0.0.1", port, **options)
    lights: list[dict[str, Any] | None] = []

    async def first_lights() -> None:
        client = SceneClient(port, origin=None, path="", headers={PROXY_HEADER: PROXY_SECRET})
        await client.connect()
        await client.send_camera()
        deadline = time.monotonic() + HANG_S
        while client.lights is None and time.monotonic() < deadline:
            await client.receive(0.1)
        lights.append(client.lights)
        await client.close()

    try:
        scene.start()
        asyncio.run(first_lights())
    finally:
        scene.stop()
    assert lights[0] is not None, "the client was sent no lights"
    assert (lights[0]["enabled"], lights[0]["cast_shadow"]) == (True, shadows)


def test_with_no_client_connected_the_update_thread_sends_nothing_until_one_comes(
    session: LiveSession, state: ServerState, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An idle server sends nothing (no poses, panel or plots); a client that connects gets updates at once."""
    port = free_port()
    scene = SceneServer(state, "127.0.0.1", port)
    calls = {"_follow_rigs": 0, "_update": 0}
    for name in calls:
        original = getattr(scene, name)

        def counted(*args: Any, _name: str = name, _original: Any = original) -> Any:
            calls[_name] += 1
            return _original(*args)

        monkeypatch.setattr(scene, name, counted)
    try:
        scene.start()
        assert scene.wait_built(HANG_S)
        # counted in the update thread's own rounds: 20 rounds with nobody watching, and no update
        assert came_true(lambda: calls["_follow_rigs"] >= 20)
        assert calls["_update"] == 0
        session.submit(SetHandleForce("test", "left", (0.0, 30.0, 0.0)))  # a move the scene must show
        for _ in range(300):
            session.tick()
        snap = session.snapshot()
        b = session.robot.mj_model.body("left/link7").id
        frame = scene.nodes.body_frames["left/link7"]
        assert np.abs(frame.position - snap.body_pos[b]).max() > POSE_DEADBAND_M  # the scene still shows the past
        with watching(scene, port):
            assert came_true(lambda: np.abs(frame.position - snap.body_pos[b]).max() <= POSE_DEADBAND_M)
            assert calls["_update"] >= 1
    finally:
        scene.stop()


def test_gui_callbacks_change_switches_and_gains_on_the_next_tick(
    session: LiveSession, state: ServerState, sent: list[Command]
) -> None:
    port = free_port()
    scene = SceneServer(state, "127.0.0.1", port)
    try:
        scene.start()
        before = session.controller.config
        assert before.switches.tau_vft
        scene.gui.gui_switches["tau_vft"].value = False  # type: ignore[misc]  # fires the callback like a browser edit
        scene.gui.gui_gains["K_q_nm_per_rad"].value = 60.0  # type: ignore[misc]
        assert session.controller.config.switches.tau_vft  # nothing changes before the tick
        session.tick()
        after = session.controller.config
        assert after.switches == before.switches._replace(tau_vft=False)
        assert after.gains.K_q_nm_per_rad == 60.0
        assert after.gains.K_rel_pos_n_per_m == before.gains.K_rel_pos_n_per_m

        # a change from elsewhere (the API) shows up in the GUI without the GUI sending it back
        n_sent = sum(isinstance(c, SetGains | SetSwitches) for c in sent)
        session.submit(SetGains(dataclasses.replace(after.gains, K_abs_pos_n_per_m=123.0)))
        for _ in range(SNAPSHOT_EVERY_TICKS + 1):
            session.tick()
        slider = scene.gui.gui_gains["K_abs_pos_n_per_m"]
        with watching(scene, port):  # the panel follows the session while someone watches it
            assert came_true(lambda: slider.value == 123.0, timeout_s=3 * USER_EDIT_HOLD_S + 2.0)
        time.sleep(0.3)
        assert sum(isinstance(c, SetGains | SetSwitches) for c in sent) == n_sent + 1  # only the API's
        assert scene.gui.gui_switches["tau_vft"].value is False
    finally:
        scene.stop()


def test_joint_dropdown_sets_the_history_joint(session: LiveSession, state: ServerState) -> None:
    scene = SceneServer(state, "127.0.0.1", free_port())
    try:
        scene.start()
        name = session.robot.joint_names[3]
        scene.gui.gui_joint.value = name  # type: ignore[misc]
        for _ in range(SNAPSHOT_EVERY_TICKS + 1):
            session.tick()
        assert session.snapshot().history_joint == 3
    finally:
        scene.stop()


def test_translation_dropdown_and_api_field_select_the_force_translation(robot, short_cmp, short_reference, tmp_path):  # type: ignore[no-untyped-def]
    session = LiveSession(robot, short_cmp[0], RunStore(tmp_path / "runs"), reference=short_reference)
    state = ServerState(data_dir=Path(tmp_path), runs=session.runs, session=session, status="running")
    scene = SceneServer(state, "127.0.0.1", 0)
    assert session.snapshot().vft_translation == "force"
    assert scene.gui.on_translation_changed("displacement") == "displacement"
    for _ in range(17):  # the next snapshot (every 16 ticks) carries it
        session.tick()
    assert session.controller.config.vft_translation == "displacement"
    assert session.snapshot().vft_translation == "displacement"
    assert scene.gui.on_translation_changed("teleport") is None  # unknown names are not sent


def test_metrics_say_why_a_held_trajectory_keeps_an_error(session: LiveSession) -> None:
    from app.server.protocol import PlayTrajectory
    from app.server.scene.gui import HOLD_HINT, metrics_text

    assert "trajectory on" in metrics_text(session) and HOLD_HINT not in metrics_text(session)
    session.submit(PlayTrajectory(False))
    for _ in range(20):
        session.tick()
    text = metrics_text(session)
    assert "trajectory held" in text and HOLD_HINT in text


# -- a client cannot break the others --------------------------------------------------------------
def test_handle_stiffness_is_per_client_and_refuses_non_finite_values(
    session: LiveSession, state: ServerState, sent: list[Command]
) -> None:
    scene = SceneServer(state, "127.0.0.1", 0)
    handles = scene.handles
    for bad in (float("nan"), float("inf"), -1.0, 0.0, 1e9, True, "500"):
        assert not handles.set_stiffness(1, bad)
        assert handles.stiffness_of(1) == HANDLE_STIFFNESS_N_PER_M  # the previous value is kept
    assert handles.set_stiffness(1, 500.0)
    tcp = session.snapshot().tcp_m[0].copy()
    offset = np.array([0.0, 0.02, 0.0])
    assert handles.on_update(1, "left", tcp + offset) is not None
    assert handles.on_update(2, "left", tcp + offset) is not None
    k = {c.client: c.stiffness_n_per_m for c in handle_commands(sent) if isinstance(c, SetHandle)}
    assert k == {"viser-1": 500.0, "viser-2": HANDLE_STIFFNESS_N_PER_M}  # client 2 is unaffected
    session.tick()
    f1, f2 = spring_force(session, "viser-1", "left"), spring_force(session, "viser-2", "left")
    np.testing.assert_allclose(f1, 500.0 / HANDLE_STIFFNESS_N_PER_M * f2, atol=1e-9)  # each with its own k


def test_a_drag_whose_force_cannot_be_computed_is_released(
    session: LiveSession, state: ServerState, sent: list[Command]
) -> None:
    scene = SceneServer(state, "127.0.0.1", 0)
    tcp = session.snapshot().tcp_m[0].copy()
    assert scene.handles.on_update(4, "left", tcp + np.array([0.0, 0.1, 0.0])) is not None
    session.tick()
    assert np.linalg.norm(session.plant.push_force_n("left")) > 5.0
    assert scene.handles.on_update(4, "left", np.array([np.nan, 0.0, 0.0])) is None
    body = tcp_handle_point(session.robot, "left")[0]
    assert handle_commands(sent)[-1] == ReleaseHandle("viser-4", body)  # released, not left applied
    session.tick()
    np.testing.assert_allclose(session.plant.push_force_n("left"), np.zeros(3))
    scene.handles.refresh(session.snapshot())
    assert isinstance(handle_commands(sent)[-1], ReleaseHandle)  # and the refresh does not bring it back


def test_gui_values_that_are_not_valid_are_refused_and_the_control_restored(
    session: LiveSession, state: ServerState, sent: list[Command]
) -> None:
    scene = SceneServer(state, "127.0.0.1", free_port())
    try:
        scene.start()
        gui = scene.gui
        before = session.snapshot().gains.K_q_nm_per_rad
        n = len(sent)
        for bad in (float("nan"), float("inf"), -3.0, 1e9):
            assert gui.on_gain_changed("K_q_nm_per_rad", bad) is None
            assert gui.gui_gains["K_q_nm_per_rad"].value == before  # back to the gain in force
        assert gui.on_switch_changed("tau_vft", "yes") is None
        assert gui.on_translation_changed("teleport") is None
        assert gui.on_joint_changed("left/a99") is None
        assert len(sent) == n  # nothing was sent
        assert gui.on_gain_changed("K_q_nm_per_rad", 40.0) is not None and len(sent) == n + 1
    finally:
        scene.stop()


@pytest.mark.parametrize("corner", ["stiffest", "softest"])
def test_the_gain_limits_are_physically_safe(
    robot_cmp_ref: tuple[Robot, CMP, Reference], tmp_path: Path, corner: str
) -> None:
    """The finding: K_q 0 or 5000 with zero damping gave endless safety-stop cycling. The corners of
    GAIN_LIMITS (every stiffness at its top and the damping at its floor, or every gain at its bottom)
    run 3 s of the task without a safety stop or a divergence."""
    robot, cmp, reference = robot_cmp_ref
    s = LiveSession(robot, cmp, RunStore(tmp_path / "runs"), reference=reference)
    values = {
        name: (limit.high if name.startswith("K_") else limit.low) if corner == "stiffest" else limit.low
        for name, limit in GAIN_LIMITS.items()
    }
    s.submit(SetGains(Gains(**values)))
    for _ in range(3000):
        s.tick()
    kinds = {e.kind for e in s.events_after(0)}
    assert not kinds & {"safety_stop", "divergence", "command_error"}, s.events_after(0)
    assert s.snapshot().gains == Gains(**values)
    assert np.all(np.isfinite(s.snapshot().q))


def test_a_build_that_fails_half_way_leaves_no_control_twice_when_it_is_tried_again(
    session: LiveSession, state: ServerState, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The update thread retries a failed build; the panel must then hold each control once."""
    from app.server.scene.gui import SceneGui

    build = SceneGui.build
    calls = []

    def fails_once(self: SceneGui, gui: Any, s: Any) -> None:
        build(self, gui, s)  # every control added, then a failure
        calls.append(1)
        if len(calls) == 1:
            raise OSError("a build that fails after its controls were added")

    monkeypatch.setattr(SceneGui, "build", fails_once)
    state.session, state.status = None, "learning"
    scene = SceneServer(state, "127.0.0.1", free_port())
    try:
        scene.start()
        state.session, state.status = session, "running"  # the update thread builds: fails, then again
        assert scene.wait_built(HANG_S)
        assert len(calls) == 2
        labels = [getattr(h, "label", None) for h in scene.server.gui._gui_input_handle_from_uuid.values()]
        assert labels.count("tau_rec") == 1 and labels.count("Variant") == 1, labels
    finally:
        scene.stop()
