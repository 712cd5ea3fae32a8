"""The viser server of the live scene: its lifecycle and the update loop.

``SceneServer(state, host, port).start()`` opens a viser server. While ``state.session`` is None (the
CMP is still being learned) it shows the status and the learning progress only; as soon as the
session appears it builds, once, the robot nodes (app.server.scene.meshes) and the control panel
(app.server.scene.gui), and gives every client its force handles (app.server.scene.handles). An
update thread then pushes poses at about 40 Hz and keeps the GUI in sync with the session a few
times per second, while a client is connected (with none it sends nothing, which cost an idle server an
eighth of a core; viser gives a client that comes what it was last sent, and the next update the rest).
Nothing is created in the 1 kHz loop: when compare mode is switched (the snapshot's
rigs change), this update thread removes the other rigs' nodes and builds the new ones', and frames
the camera for the new count; the main rig's nodes and handles stay.

The session is only ever driven through ``session.submit`` and read through ``session.snapshot``,
``session.history``, ``session.metrics`` and ``session.recent_events``.
"""

from __future__ import annotations

import logging
import threading
import time

import mujoco
import numpy as np
import viser

from app.robot import SCENE_PATH
from app.server.protocol import Snapshot
from app.server.proxy import close_share_feature, guarded_internal_port
from app.server.scene.gui import SceneGui
from app.server.scene.handles import ForceHandles
from app.server.scene.link_handles import LinkHandles
from app.server.scene.loop_safe import install as install_loop_safe_events
from app.server.scene.meshes import RobotNodes, build_robot_nodes, place, set_abs_frames_visible, update_nodes
from app.server.scene.rigs import (
    RigNodes,
    build_rig_nodes,
    framing_points,
    remove_rig_nodes,
    rig_names,
    update_rig_nodes,
)
from app.server.session import SessionAPI
from app.server.state import ServerState

log = logging.getLogger(__name__)

UPDATE_HZ = 40.0  # poses, arrows, handles, drag refresh
GUI_SYNC_HZ = 5.0  # GUI values, metrics text, status
PLOT_HZ = 4.0
#: Where the initial camera looks from: behind the arms and above (world), so that the left arm is on
#: the left of the screen and both arms are at the same depth.
CAMERA_DIRECTION = (-1.0, -0.15, 0.9)
#: viser's default vertical field of view [rad], and the room left around the arms in the view.
CAMERA_FOV_RAD = np.deg2rad(75.0)
CAMERA_MARGIN = 1.5
#: What may go wrong in one update of the scene (a client leaving mid-send, a session restarting).
SCENE_ERRORS = (RuntimeError, ValueError, KeyError, OSError)


def framing_camera(
    points_m: np.ndarray, direction: tuple[float, float, float] = CAMERA_DIRECTION, fov_rad: float = CAMERA_FOV_RAD
) -> tuple[np.ndarray, np.ndarray]:
    """A camera (position, look-at) [m] that sees every point, looking at their centre from a direction.

    The points' bounding sphere (centre of their box, radius to the farthest point) fits in the
    field of view with CAMERA_MARGIN to spare.
    """
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    centre = 0.5 * (p.min(axis=0) + p.max(axis=0))
    radius = max(float(np.linalg.norm(p - centre, axis=1).max()), 0.1)
    d = np.asarray(direction, dtype=float)
    distance = CAMERA_MARGIN * radius / np.sin(0.5 * fov_rad)
    return centre + distance * d / np.linalg.norm(d), centre


def home_points() -> np.ndarray:
    """The bodies and TCP sites of the scene model at its home keyframe [m] (what the camera frames)."""
    model = mujoco.MjModel.from_xml_path(str(SCENE_PATH))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_kinematics(model, data)
    return np.vstack([data.xpos[1:], data.site_xpos])


class SceneServer:
    """The viser scene of the live session (see the module docstring).

    Args:
        state: the server's shared state; ``state.session`` may still be None when started.
        host: interface to listen on (loopback: the main port proxies it, see app.server.proxy).
        port: TCP port; 0 lets the OS choose one.
        n_rigs: how many rigs the first camera frames (compare mode's, known from the start).
        shadows: whether the default lights cast shadows (``serve --no-shadows`` turns them off).

    Attributes:
        handles: every client's force handles and spring stiffness.
        gui: the shared control panel.
        nodes: the robot's scene nodes (after the build).
    """

    def __init__(self, state: ServerState, host: str, port: int, n_rigs: int = 1, shadows: bool = True) -> None:
        self._state = state
        self._shadows = shadows  # whether the default lights cast shadows (serve --no-shadows)
        self._n_rigs = n_rigs  # compare mode's rigs, known from the start: the first camera frames them all
        self._host = host
        self._port = port
        self._server: viser.ViserServer | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._built = threading.Event()
        self._lock = threading.RLock()
        self.handles = ForceHandles(state)
        self.links = LinkHandles(state, self.handles.stiffness_of)
        self.gui = SceneGui(state, self._set_frames_visible)
        self.nodes = RobotNodes()
        self.rig_nodes = RigNodes()  # compare mode's other rigs (app.server.scene.rigs)

    # -- lifecycle ---------------------------------------------------------------------------------
    @property
    def server(self) -> viser.ViserServer:
        """The running viser server (RuntimeError before start)."""
        if self._server is None:
            raise RuntimeError("the scene server is not started")
        return self._server

    @property
    def built(self) -> bool:
        """Whether the robot scene and the GUI have been built (the session appeared)."""
        return self._built.is_set()

    def wait_built(self, timeout_s: float) -> bool:
        """Block until the scene is built or timeout_s [s] passed; returns whether it is built."""
        return self._built.wait(timeout_s)

    def start(self) -> int:
        """Start the viser server and the update thread.

        Returns:
            The port the server listens on (also stored in ``state.viser_port``).

        Raises:
            RuntimeError: already started, the requested port is busy (viser would silently take
                the next free one; this refuses instead, after stopping that server), or viser's share
                handlers cannot be removed.
        """
        if self._server is not None:
            raise RuntimeError("the scene server is already started")
        install_loop_safe_events()  # before viser makes its message buffers (app.server.scene.loop_safe)
        with guarded_internal_port():  # only the proxy's requests pass the handshake
            server = viser.ViserServer(host=self._host, port=self._port, verbose=False)
        try:
            close_share_feature(server)
        except RuntimeError:
            server.stop()
            raise
        real_port = server.get_port()
        if self._port != 0 and real_port != self._port:
            server.stop()
            raise RuntimeError(
                f"port {self._port} is busy (viser would have used {real_port} instead); "
                "free it or choose another port for the 3D scene"
            )
        self._server = server
        server.initial_camera.up = (0.0, 0.0, 1.0)
        # set before any client connects (viser sends the initial camera on connect), for every rig that the
        # session will have: a client that comes while the CMP is learned gets the right framing at once
        server.initial_camera.position, server.initial_camera.look_at = framing_camera(
            framing_points(home_points(), self._n_rigs)
        )
        # viser lights PBR materials with a default HDRI environment. Our meshes are plain matte colours:
        # with and without it the scene looked the same in our screenshots, and a browser rendering WebGL
        # in software (no GPU) spent about 5 s prefiltering it before its first frame, with every click and
        # key waiting behind it. The default lights stay, with their shadows unless told otherwise: such a
        # browser drew a frame of this scene in 760 ms of CPU with them and in 220 ms without.
        server.scene.configure_environment_map(hdri=None)
        server.scene.configure_default_lights(cast_shadow=self._shadows)
        server.on_client_connect(self._on_client_connect)
        server.on_client_disconnect(self._on_client_disconnect)
        self.gui.build_status(server.gui)
        if self._state.session is not None:
            self._build(self._state.session)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="scene-update", daemon=True)
        self._thread.start()
        self._state.viser_port = real_port
        return real_port

    def stop(self) -> None:
        """Release every client's handle force, stop the update thread and the viser server."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.handles.release_all()
        self.links.release_all()
        if self._server is not None:
            self._server.stop()
            self._server = None
        with self._lock:  # a later start() builds everything anew on its new server
            self._built.clear()
            self.nodes = RobotNodes()
            self.rig_nodes = RigNodes()
            self.gui.clear()
        self._state.viser_port = None
        self._state.scene_clients = 0

    # -- clients -----------------------------------------------------------------------------------
    def _on_client_connect(self, client: viser.ClientHandle) -> None:
        """Count the client and give it its own handles (once the scene is built)."""
        self._count_clients()
        session = self._state.session
        with self._lock:
            if not self._built.is_set() or self.handles.has(client.client_id):
                return
            tcp = session.snapshot().tcp_m if session is not None else np.zeros((2, 3))
            try:
                self.handles.connect(client, tcp)
            except SCENE_ERRORS as exc:
                log.warning("setting up scene client %d failed: %s", client.client_id, exc)
        if client.client_id not in self.server.get_clients():  # it left while we were adding
            self.handles.on_disconnect(client.client_id)

    def _on_client_disconnect(self, client: viser.ClientHandle) -> None:
        self.handles.on_disconnect(client.client_id)
        self.links.on_disconnect(client.client_id)
        self._count_clients()

    def _count_clients(self) -> None:
        if self._server is not None:
            self._state.scene_clients = len(self._server.get_clients())

    # -- building ----------------------------------------------------------------------------------
    def _build(self, session: SessionAPI) -> None:
        """Create every scene node and GUI element, once."""
        with self._lock:
            if self._built.is_set():
                return
            snap = session.snapshot()
            if self._n_rigs > 1 and len(snap.rigs) < self._n_rigs:
                return  # compare mode, before the loop's first snapshot of its rigs (built once: wait for it)
            try:
                self.nodes = build_robot_nodes(self.server.scene, session.robot.mj_model, snap)
                self.links.attach(session.robot.mj_model, self.nodes.meshes)
                self.rig_nodes = build_rig_nodes(self.server, session.robot.mj_model, snap)
                self._frame(max(len(snap.rigs), 1))
                self.gui.build(self.server.gui, session)
            except BaseException:
                # the update thread tries again: the panel goes back to the status alone first, or a
                # second build would add its controls beside the ones the failed one had added (the
                # scene's nodes are replaced by name, the GUI's are not)
                self.server.gui.reset()
                self.gui.clear()
                self.gui.build_status(self.server.gui)
                raise
            self._built.set()
        for client in self.server.get_clients().values():
            self._on_client_connect(client)

    def _frame(self, n_rigs: int) -> None:
        """Frame n_rigs rigs side by side, for new clients and every client now (unless already framed)."""
        if n_rigs == self._n_rigs:
            return
        self._n_rigs = n_rigs
        camera = self.server.initial_camera
        camera.position, camera.look_at = framing_camera(framing_points(home_points(), n_rigs))
        for client in self.server.get_clients().values():
            client.camera.position, client.camera.look_at = camera.position, camera.look_at

    def _rebuild_rigs(self, session: SessionAPI, snap: Snapshot) -> None:
        """Compare mode was switched: the old rigs' nodes go, the new rigs' come, the camera frames them."""
        with self._lock:
            remove_rig_nodes(self.rig_nodes)
            self.rig_nodes = RigNodes()  # nothing half-built is left behind if the build fails
            nodes = build_rig_nodes(self.server, session.robot.mj_model, snap)
            self._frame(max(len(snap.rigs), 1))
            self.rig_nodes = nodes  # last: what the update and the readers see is complete
        log.info("the scene now shows %d rigs", max(len(snap.rigs), 1))

    def _set_frames_visible(self, visible: bool) -> None:
        set_abs_frames_visible(self.nodes, visible)

    # -- the update loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / UPDATE_HZ
        next_gui = next_plot = 0.0
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                session = self._state.session
                if session is None or not self._built.is_set():
                    if session is not None:
                        self._build(session)
                    elif t0 >= next_gui:  # still learning: the status only
                        self.gui.update_status()
                        next_gui = t0 + 1.0 / GUI_SYNC_HZ
                elif not self.server.get_clients():
                    # nobody watches: nothing to send (viser keeps what it was last sent for a client that
                    # comes, and the update after it comes sends the poses, the panel and the plots anew)
                    self._follow_rigs(session, session.snapshot())
                    next_gui = next_plot = 0.0
                else:
                    self._update(session, t0 >= next_gui, t0 >= next_plot)
                    if t0 >= next_gui:
                        next_gui = t0 + 1.0 / GUI_SYNC_HZ
                    if t0 >= next_plot:
                        next_plot = t0 + 1.0 / PLOT_HZ
            except SCENE_ERRORS as exc:
                log.warning("scene update failed: %s: %s", type(exc).__name__, exc, exc_info=exc)
                self._stop.wait(1.0)
            except Exception:  # anything else (a bug, a file that breaks a parser): the panel keeps updating
                log.exception("scene update failed unexpectedly; going on")
                self._stop.wait(1.0)
            self._stop.wait(max(0.0, period - (time.monotonic() - t0)))

    def _follow_rigs(self, session: SessionAPI, snap: Snapshot) -> None:
        """Rebuild the rigs' nodes if compare mode was switched (also while nobody watches)."""
        if rig_names(snap) != self.rig_nodes.built_for:
            self._rebuild_rigs(session, snap)

    def _update(self, session: SessionAPI, gui: bool, plots: bool) -> None:
        snap = session.snapshot()
        self._follow_rigs(session, snap)
        self.handles.refresh(snap)
        server = self.server
        with server.atomic():
            update_nodes(self.nodes, snap, bool(self.gui.gui_show_frames.value))
            update_rig_nodes(self.rig_nodes, snap, gui)
            connected = set(server.get_clients())  # a leaving client is dropped there before our callback
            for gizmo, i in self.handles.idle_gizmos(connected):
                place(gizmo, snap.tcp_m[i])
            self.links.refresh(snap, connected)
        if gui:
            self.gui.sync(session, snap)
        if plots:
            self.gui.update_plots(session)
