"""The live 3D scene: a viser server that draws the two arms and lets browsers push them.

``SceneServer(state, host, port).start()`` opens a viser server. While ``state.session`` is None (the
CMP is still being learned) it shows the status and the learning progress only; as soon as the
session appears it builds, once, the scene (one frame per MuJoCo body, drawn from the model's geoms;
the table and the floor; force arrows; the absolute frames) and the GUI (switches, gains, run
buttons, live plots, metrics). An update thread then pushes poses at about 40 Hz and keeps the GUI
in sync with the session a few times per second. Nothing is created in the update loop.

The session is only ever driven through ``session.submit`` and read through ``session.snapshot``,
``session.history``, ``session.metrics`` and ``session.events``.

Force handles: every browser gets its **own** pair of translation gizmos (``/left/handle`` and
``/right/handle`` in ``client.scene``), not one shared pair in ``server.scene``. A shared gizmo is a
single scene node whose pose viser mirrors to every client, so two people dragging would fight
over it and the server's "follow the TCP" updates would move the gizmo under the other person's
mouse. With client-scoped gizmos each browser pushes independently: its spring force is sent as
``SetHandleForce(client="viser-<client id>", ...)``, the session sums the forces of all clients per
arm (and clamps each to ``MAX_HANDLE_FORCE_N``), and a release or a disconnect only removes that
client's force. Everyone sees the resulting motion and the applied-force arrows, which are shared.

The spring force is ``k (handle - tcp)``; it is sent on every drag event and refreshed by the
update loop while the drag lasts, so that a handle held still keeps pulling as the arm follows.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import trimesh
import viser
import viser.transforms as vtf
from viser import uplot

from app.control import VFT_TRANSLATIONS, Gains, Switches
from app.errors import InputError
from app.robot import ARMS, Arm, check_arm
from app.server.session import (
    Command,
    Pause,
    PlayTrajectory,
    ReleaseClient,
    Reset,
    SessionAPI,
    SetGains,
    SetHandleForce,
    SetSwitches,
    SetTranslation,
    Snapshot,
    StartRecording,
    StopRecording,
)
from app.server.state import ServerState

if TYPE_CHECKING:
    from viser._gui_handles import GuiProgressBarHandle  # not exported by viser 1.1.1

logger = logging.getLogger(__name__)

#: Default stiffness of the virtual spring between a drag handle and its TCP [N/m].
HANDLE_STIFFNESS_N_PER_M = 200.0
HANDLE_STIFFNESS_RANGE_N_PER_M = (10.0, 1000.0)
#: Length of a force arrow per newton [m/N].
FORCE_ARROW_M_PER_N = 0.01
#: The estimated-force arrow is drawn this far beside the applied one (they are often equal) [m].
ESTIMATED_ARROW_OFFSET_M = 0.03
#: Forces below this magnitude hide their arrow [N].
FORCE_HIDE_BELOW_N = 0.5
UPDATE_HZ = 40.0  # poses, arrows, handles, drag refresh
GUI_SYNC_HZ = 5.0  # GUI values, metrics text, status
PLOT_HZ = 4.0
PLOT_SECONDS = 10.0
#: A GUI control the user touched is not overwritten from the session for this long [s].
USER_EDIT_HOLD_S = 0.5
EVENTS_SHOWN = 5
SWITCH_NAMES = ("tau_rec", "tau_biman", "tau_vft")
#: Gain sliders: field of Gains -> (label, min, max, step).
GAIN_SLIDERS: dict[str, tuple[str, float, float, float]] = {
    "K_q_nm_per_rad": ("K_q [Nm/rad]", 5.0, 200.0, 1.0),
    "K_abs_pos_n_per_m": ("K_abs position [N/m]", 0.0, 500.0, 1.0),
    "K_rel_pos_n_per_m": ("K_rel position [N/m]", 0.0, 5000.0, 10.0),
    "K_rel_rot_nm_per_rad": ("K_rel rotation [Nm/rad]", 0.0, 100.0, 0.5),
}
CAMERA_POSITION_M = (1.65, -1.05, 1.0)
CAMERA_LOOK_AT_M = (0.45, 0.12, 0.22)
APPLIED_RGB = (150, 40, 230)  # purple: distinct from the gizmo axes (red, green, blue)
ESTIMATED_RGB = (0, 175, 175)  # teal
PLOT_COLOURS = ("#d62728", "#1f77b4", "#ff7f0e", "#2ca02c")


# -- pure helpers ----------------------------------------------------------------------------------
def handle_spring_force(handle_pos: np.ndarray, tcp_pos: np.ndarray, k_n_per_m: float) -> np.ndarray:
    """The force of a virtual spring from the TCP to a drag handle.

    Args:
        handle_pos: position of the handle [m, world], shape (3,).
        tcp_pos: position of the TCP [m, world], shape (3,).
        k_n_per_m: spring stiffness [N/m], finite and >= 0.

    Returns:
        The force on the TCP [N, world], ``k (handle - tcp)``, shape (3,). Not clamped: the session
        clamps handle forces to MAX_HANDLE_FORCE_N.

    Raises:
        InputError: a position is not three finite numbers, or the stiffness is negative or not finite.
    """
    h = np.asarray(handle_pos, dtype=float)
    t = np.asarray(tcp_pos, dtype=float)
    if h.shape != (3,) or t.shape != (3,) or not (np.all(np.isfinite(h)) and np.all(np.isfinite(t))):
        raise InputError(f"handle and TCP positions must be three finite numbers in m, got {handle_pos!r}, {tcp_pos!r}")
    if not np.isfinite(k_n_per_m) or k_n_per_m < 0.0:
        raise InputError(f"handle stiffness must be finite and >= 0 N/m, got {k_n_per_m!r}")
    return float(k_n_per_m) * (h - t)


def client_name(client_id: int) -> str:
    """The session's name for a viser client (the key of its handle forces)."""
    return f"viser-{client_id}"


def force_arrow_points(
    origin_m: np.ndarray, force_n: np.ndarray, m_per_n: float = FORCE_ARROW_M_PER_N, side_offset_m: float = 0.0
) -> np.ndarray:
    """Start and end of a force arrow drawn from a point.

    Args:
        origin_m: where the force acts [m, world], shape (3,).
        force_n: the force [N, world], shape (3,).
        m_per_n: arrow length per newton [m/N].
        side_offset_m: shift of the whole arrow perpendicular to the force (and horizontal when
            possible) [m], so that two arrows of nearly equal forces are drawn side by side.

    Returns:
        Array of shape (1, 2, 3) [m], as viser's ``add_arrows`` expects.
    """
    o = np.asarray(origin_m, dtype=float)
    f = np.asarray(force_n, dtype=float)
    if side_offset_m:
        side = np.cross(f, (0.0, 0.0, 1.0))
        if np.linalg.norm(side) < 1e-9 * max(1.0, float(np.linalg.norm(f))):
            side = np.array([0.0, 1.0, 0.0])  # a vertical (or zero) force
        o = o + side_offset_m * side / np.linalg.norm(side)
    return np.stack([o, o + m_per_n * f])[None].astype(np.float32)


def geom_mesh(geom_type: int, size: np.ndarray) -> trimesh.Trimesh | None:
    """A triangle mesh of a MuJoCo primitive geom in its own frame (MuJoCo's size conventions).

    Args:
        geom_type: an ``mujoco.mjtGeom`` value.
        size: the geom's ``geom_size`` row (half-sizes / radius, half-length) [m].

    Returns:
        The mesh, or None for types drawn otherwise (plane) or not drawn (mesh, height field).
    """
    g = mujoco.mjtGeom
    if geom_type == g.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(height=2.0 * size[1], radius=size[0], count=[24, 12])
    if geom_type == g.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=size[0], height=2.0 * size[1], sections=32)
    if geom_type == g.mjGEOM_BOX:
        return trimesh.creation.box(extents=2.0 * np.asarray(size[:3]))
    if geom_type == g.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    if geom_type == g.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        mesh.apply_scale(np.asarray(size[:3]))
        return mesh
    return None


def geom_rgba(model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """The colour of a geom (its material's when the geom keeps MuJoCo's default colour), RGBA in 0..1."""
    rgba = np.array(model.geom_rgba[geom_id], dtype=float)
    mat = int(model.geom_matid[geom_id])
    if mat >= 0 and np.allclose(rgba, (0.5, 0.5, 0.5, 1.0)):
        rgba = np.array(model.mat_rgba[mat], dtype=float)
    return rgba


def _rgb255(rgba: np.ndarray) -> tuple[int, int, int]:
    r, g, b = (round(255 * float(np.clip(c, 0.0, 1.0))) for c in rgba[:3])
    return r, g, b


class SceneServer:
    """The viser scene of the live session (see the module docstring).

    Args:
        state: the server's shared state; ``state.session`` may still be None when started.
        host: interface to listen on.
        port: TCP port; 0 lets the OS choose one.

    Attributes:
        body_frames: scene frame of every MuJoCo body that has geoms, by body name (after the build).
        handle_stiffness_n_per_m: the drag spring stiffness [N/m] (the GUI slider sets it).
    """

    # GUI handles, created once in _build_gui (after the session appeared).
    gui_status: viser.GuiMarkdownHandle
    gui_progress: GuiProgressBarHandle
    gui_pause: viser.GuiButtonHandle
    gui_reset: viser.GuiButtonHandle
    gui_trajectory: viser.GuiButtonHandle
    gui_recording: viser.GuiButtonHandle
    gui_handle_k: viser.GuiSliderHandle[float]
    gui_show_frames: viser.GuiCheckboxHandle
    gui_joint: viser.GuiDropdownHandle[str]
    gui_translation: viser.GuiDropdownHandle[str]
    gui_plot_errors: viser.GuiUplotHandle
    gui_plot_forces: viser.GuiUplotHandle
    gui_plot_terms: viser.GuiUplotHandle
    gui_metrics: viser.GuiMarkdownHandle

    def __init__(self, state: ServerState, host: str, port: int) -> None:
        self._state = state
        self._host = host
        self._port = port
        self._server: viser.ViserServer | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._built = threading.Event()
        self._lock = threading.RLock()  # drags, client handles, pending edits, build
        self._sync_local = threading.local()  # marks GUI assignments made by the sync itself
        self.handle_stiffness_n_per_m = HANDLE_STIFFNESS_N_PER_M
        self._drags: dict[tuple[int, Arm], np.ndarray] = {}
        self._client_handles: dict[int, dict[Arm, viser.TransformControlsHandle]] = {}
        self._pending_switches: tuple[Switches, float] | None = None
        self._pending_gains: tuple[Gains, float] | None = None
        self.body_frames: dict[str, viser.FrameHandle] = {}
        self._body_ids: dict[str, int] = {}
        self.gui_switches: dict[str, viser.GuiCheckboxHandle] = {}
        self.gui_gains: dict[str, viser.GuiSliderHandle[float]] = {}
        self._arrows: dict[tuple[Arm, str], viser.ArrowsHandle] = {}
        self._abs_frames: dict[str, viser.FrameHandle] = {}
        self._last_pose_tick = -1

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
            RuntimeError: already started, or the requested port is busy (viser would silently take
                the next free one; this refuses instead, after stopping that server).
        """
        if self._server is not None:
            raise RuntimeError("the scene server is already started")
        server = viser.ViserServer(host=self._host, port=self._port, verbose=False)
        real_port = server.get_port()
        if self._port != 0 and real_port != self._port:
            server.stop()
            raise RuntimeError(
                f"port {self._port} is busy (viser would have used {real_port} instead); "
                "free it or choose another port for the 3D scene"
            )
        self._server = server
        server.initial_camera.position = CAMERA_POSITION_M
        server.initial_camera.look_at = CAMERA_LOOK_AT_M
        server.initial_camera.up = (0.0, 0.0, 1.0)
        server.on_client_connect(self._on_client_connect_event)
        server.on_client_disconnect(self._on_client_disconnect_event)
        self._build_status()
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
        session = self._state.session
        with self._lock:
            clients = {cid for cid, _ in self._drags} | set(self._client_handles)
            self._drags.clear()
            self._client_handles.clear()
            if session is not None:
                for cid in clients:
                    self._submit(session, ReleaseClient(client_name(cid)))
        if self._server is not None:
            self._server.stop()
            self._server = None
        with self._lock:  # a later start() builds everything anew on its new server
            self._built.clear()
            self.body_frames.clear()
            self._body_ids.clear()
            self.gui_switches.clear()
            self.gui_gains.clear()
            self._arrows.clear()
            self._abs_frames.clear()
            self._last_pose_tick = -1
        self._state.viser_port = None
        self._state.scene_clients = 0

    # -- drag handles (the methods viser's callbacks call) ----------------------------------------
    def _on_handle_update(self, client_id: int, arm: str, position: np.ndarray) -> np.ndarray | None:
        """A client moved (or grabbed) its handle: remember it and send the spring force.

        Args:
            client_id: viser's client id.
            arm: "left" or "right".
            position: the handle's position [m, world].

        Returns:
            The force sent [N, world], or None when there is no session yet.

        Raises:
            UnknownNameError: arm is not an arm. InputError: the position is not three finite numbers.
        """
        session = self._state.session
        arm_ = check_arm(arm)
        if session is None:
            return None
        pos = np.asarray(position, dtype=float).copy()
        tcp = session.snapshot().tcp_m[ARMS.index(arm_)]
        force = handle_spring_force(pos, tcp, self.handle_stiffness_n_per_m)
        with self._lock:
            self._drags[(client_id, arm_)] = pos
            self._submit(session, SetHandleForce(client_name(client_id), arm_, _as_tuple(force)))
        return force

    def _on_handle_release(self, client_id: int, arm: str) -> None:
        """A client let go of its handle: remove its force and snap the handle back to the TCP."""
        session = self._state.session
        arm_ = check_arm(arm)
        with self._lock:
            self._drags.pop((client_id, arm_), None)
            handle = self._client_handles.get(client_id, {}).get(arm_)
            if session is not None:
                self._submit(session, SetHandleForce(client_name(client_id), arm_, None))
        if handle is not None and session is not None:
            handle.position = session.snapshot().tcp_m[ARMS.index(arm_)]

    def _on_client_disconnect(self, client_id: int) -> None:
        """A client left: forget its handles and release all its forces."""
        session = self._state.session
        with self._lock:
            for arm in ARMS:
                self._drags.pop((client_id, arm), None)
            self._client_handles.pop(client_id, None)
            if session is not None:
                self._submit(session, ReleaseClient(client_name(client_id)))
        self._count_clients()

    def _refresh_drags(self, snap: Snapshot) -> None:
        """Re-send the spring force of every active drag against the current TCP."""
        session = self._state.session
        if session is None:
            return
        with self._lock:
            for (cid, arm), pos in self._drags.items():
                force = handle_spring_force(pos, snap.tcp_m[ARMS.index(arm)], self.handle_stiffness_n_per_m)
                self._submit(session, SetHandleForce(client_name(cid), arm, _as_tuple(force)))

    def _on_client_connect(self, client: viser.ClientHandle) -> None:
        """Give a client its own pair of drag handles (once the scene is built)."""
        self._count_clients()
        with self._lock:
            if not self._built.is_set() or client.client_id in self._client_handles:
                return
            session = self._state.session
            tcp = session.snapshot().tcp_m if session is not None else np.zeros((2, 3))
            handles: dict[Arm, viser.TransformControlsHandle] = {}
            for i, arm in enumerate(ARMS):
                handle = client.scene.add_transform_controls(
                    f"/{arm}/handle",
                    scale=0.25,
                    disable_rotations=True,
                    depth_test=False,
                    opacity=0.9,
                    position=tcp[i],
                )
                handle.on_update(self._make_handle_callback(client.client_id, arm))
                handles[arm] = handle
            self._client_handles[client.client_id] = handles
        if client.client_id not in self.server.get_clients():  # it left while we were adding
            self._on_client_disconnect(client.client_id)

    def _make_handle_callback(self, client_id: int, arm: Arm) -> Any:
        # async: runs on viser's event loop, so start/update/end arrive in order (a sync callback
        # runs in a thread pool, where a late "update" could re-open a drag after its "end").
        async def on_update(event: viser.TransformControlsEvent) -> None:
            cid = event.client_id if event.client_id is not None else client_id
            try:
                if event.phase == "end":
                    self._on_handle_release(cid, arm)
                else:
                    self._on_handle_update(cid, arm, event.target.position)
            except Exception:
                logger.exception("drag handle callback failed")

        return on_update

    def _on_client_connect_event(self, client: viser.ClientHandle) -> None:
        try:
            self._on_client_connect(client)
        except Exception:
            logger.exception("setting up a scene client failed")

    def _on_client_disconnect_event(self, client: viser.ClientHandle) -> None:
        try:
            self._on_client_disconnect(client.client_id)
        except Exception:
            logger.exception("releasing a scene client failed")

    def _count_clients(self) -> None:
        if self._server is not None:
            self._state.scene_clients = len(self._server.get_clients())

    # -- GUI callbacks -----------------------------------------------------------------------------
    def _on_switch_changed(self, name: str, value: bool) -> Switches | None:
        """A switch checkbox changed: send the switches with this one changed.

        Returns:
            The switches sent, or None (no session, or the change came from the GUI sync itself).
        """
        session = self._state.session
        if session is None or self._in_sync() or name not in SWITCH_NAMES:
            return None
        with self._lock:
            base = self._recent(self._pending_switches) or session.snapshot().switches
            new = base._replace(**{name: bool(value)})
            self._pending_switches = (new, time.monotonic())
            self._submit(session, SetSwitches(new))
        return new

    def _on_translation_changed(self, translation: str) -> str | None:
        """The translation dropdown changed: what tau_vft copies, the force (paper) or the displacement."""
        session = self._state.session
        if session is None or self._in_sync() or translation not in ("force", "displacement"):
            return None
        self._submit(session, SetTranslation(translation))  # type: ignore[arg-type]
        return translation

    def _on_gain_changed(self, field: str, value: float) -> Gains | None:
        """A gain slider moved: send the gains with this field changed (the others as they are).

        Returns:
            The gains sent, or None (no session, sync-made change, or a refused value).
        """
        session = self._state.session
        if session is None or self._in_sync() or field not in GAIN_SLIDERS:
            return None
        with self._lock:
            base = self._recent(self._pending_gains) or session.snapshot().gains
            try:
                new = replace(base, **{field: float(value)})
            except InputError as exc:
                logger.warning("gain refused: %s", exc)
                return None
            self._pending_gains = (new, time.monotonic())
            self._submit(session, SetGains(new))
        return new

    def _on_joint_changed(self, joint_name: str) -> None:
        """The plotted joint changed: the session records that joint's torque terms from now on."""
        session = self._state.session
        if session is not None and joint_name in session.robot.joint_names:
            session.history_joint = session.robot.joint_names.index(joint_name)

    def _on_pause_clicked(self) -> None:
        session = self._state.session
        if session is not None:
            self._submit(session, Pause(not session.snapshot().paused))

    def _on_reset_clicked(self) -> None:
        session = self._state.session
        if session is not None:
            self._submit(session, Reset())

    def _on_trajectory_clicked(self) -> None:
        session = self._state.session
        if session is not None:
            self._submit(session, PlayTrajectory(not session.snapshot().playing))

    def _on_recording_clicked(self) -> None:
        session = self._state.session
        if session is not None:
            recording = session.snapshot().recording is not None
            self._submit(session, StopRecording() if recording else StartRecording(note="viser scene"))

    def _on_handle_k_changed(self, value: float) -> None:
        lo, hi = HANDLE_STIFFNESS_RANGE_N_PER_M
        self.handle_stiffness_n_per_m = float(np.clip(value, lo, hi))

    def _in_sync(self) -> bool:
        return bool(getattr(self._sync_local, "active", False))

    @contextlib.contextmanager
    def _syncing(self) -> Iterator[None]:
        """GUI assignments made inside fire our callbacks synchronously; they must not send commands."""
        self._sync_local.active = True
        try:
            yield
        finally:
            self._sync_local.active = False

    @staticmethod
    def _recent(pending: tuple[Any, float] | None) -> Any:
        """The value this scene sent last, while the session may not have published it yet."""
        if pending is not None and time.monotonic() - pending[1] < USER_EDIT_HOLD_S:
            return pending[0]
        return None

    @staticmethod
    def _submit(session: SessionAPI, command: Command) -> None:
        try:
            session.submit(command)
        except InputError as exc:  # a full queue: drop this one, the next event sends again
            logger.warning("command dropped: %s", exc)

    # -- building ----------------------------------------------------------------------------------
    def _build_status(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_layout="collapsible", control_width="medium", show_share_button=False)
        self.gui_status = gui.add_markdown(self._status_text(), order=0)
        self.gui_progress = gui.add_progress_bar(100 * self._state.learning_progress, animated=True, order=1)

    def _status_text(self) -> str:
        st = self._state
        if st.status == "error":
            return f"**Error:** {st.error or 'unknown'}"
        if st.session is None:
            progress = 100 * st.learning_progress
            return f"**{st.status}**: learning the CMP, {progress:.0f} %. The scene appears when it is ready."
        return f"**{st.status}** (clients: {st.scene_clients})"

    def _build(self, session: SessionAPI) -> None:
        """Create every scene node and GUI element, once."""
        with self._lock:
            if self._built.is_set():
                return
            self._build_scene(session)
            self._build_gui(session)
            self.gui_progress.visible = False
            self._built.set()
        for client in self.server.get_clients().values():
            self._on_client_connect_event(client)

    def _build_scene(self, session: SessionAPI) -> None:
        scene = self.server.scene
        model = session.robot.mj_model
        snap = session.snapshot()
        for b in range(model.nbody):
            geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == b]
            if not geoms:
                continue
            name = model.body(b).name
            if b == 0:
                parent = "/world"
            else:
                parent = f"/robot/{name}"
                self.body_frames[name] = scene.add_frame(
                    parent, show_axes=False, position=snap.body_pos[b], wxyz=snap.body_quat[b]
                )
                self._body_ids[name] = b
            for g in geoms:
                self._add_geom(scene, model, g, f"{parent}/{model.geom(g).name or f'geom{g}'}")
        for arm in ARMS:
            for kind, rgb in (("applied", APPLIED_RGB), ("estimated", ESTIMATED_RGB)):
                self._arrows[(arm, kind)] = scene.add_arrows(
                    f"/{arm}/force/{kind}",
                    np.zeros((1, 2, 3), dtype=np.float32),
                    rgb,
                    shaft_radius=0.006,
                    head_radius=0.016,
                    head_length=0.035,
                    visible=False,
                )
        for kind, colour in (("actual", (240, 200, 0)), ("desired", (60, 200, 90))):
            self._abs_frames[kind] = scene.add_frame(
                f"/abs/{kind}", axes_length=0.12, axes_radius=0.005, origin_color=colour, visible=False
            )

    @staticmethod
    def _add_geom(scene: viser.SceneApi, model: mujoco.MjModel, g: int, path: str) -> None:
        rgba = geom_rgba(model, g)
        pos, quat = model.geom_pos[g], model.geom_quat[g]
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            size = model.geom_size[g]
            scene.add_grid(
                path,
                width=2.0 * float(size[0]),
                height=2.0 * float(size[1]),
                cell_size=0.25,
                section_size=1.0,
                plane_color=_rgb255(rgba * 1.6),
                plane_opacity=1.0,
                position=pos,
                wxyz=quat,
            )
            return
        mesh = geom_mesh(int(model.geom_type[g]), model.geom_size[g])
        if mesh is None:
            return
        scene.add_mesh_simple(
            path,
            np.asarray(mesh.vertices, dtype=np.float32),
            np.asarray(mesh.faces, dtype=np.uint32),
            color=_rgb255(rgba),
            opacity=float(rgba[3]) if rgba[3] < 1.0 else None,
            position=pos,
            wxyz=quat,
        )

    def _build_gui(self, session: SessionAPI) -> None:
        gui = self.server.gui
        snap = session.snapshot()
        with gui.add_folder("Feed-forward terms", order=10):
            for name in SWITCH_NAMES:
                box = gui.add_checkbox(name, bool(getattr(snap.switches, name)))
                box.on_update(self._switch_callback(name))
                self.gui_switches[name] = box
            self.gui_translation = gui.add_dropdown(
                "tau_vft copies", VFT_TRANSLATIONS, initial_value=snap.vft_translation
            )

            @self.gui_translation.on_update
            def _(_: Any) -> None:
                self._on_translation_changed(str(self.gui_translation.value))

        with gui.add_folder("Gains", order=20):
            for field, (label, lo, hi, step) in GAIN_SLIDERS.items():
                value = float(np.clip(getattr(snap.gains, field), lo, hi))
                slider = gui.add_slider(label, min=lo, max=hi, step=step, initial_value=value)
                slider.on_update(self._gain_callback(field))
                self.gui_gains[field] = slider
        with gui.add_folder("Run", order=30):
            self.gui_pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.gui_pause.on_click(lambda _: self._on_pause_clicked())
            self.gui_reset = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.gui_reset.on_click(lambda _: self._on_reset_clicked())
            self.gui_trajectory = gui.add_button("Stop trajectory")
            self.gui_trajectory.on_click(lambda _: self._on_trajectory_clicked())
            self.gui_recording = gui.add_button("Start recording", icon=viser.Icon.PLAYER_RECORD)
            self.gui_recording.on_click(lambda _: self._on_recording_clicked())
        with gui.add_folder("Interaction", order=40):
            lo, hi = HANDLE_STIFFNESS_RANGE_N_PER_M
            self.gui_handle_k = gui.add_slider(
                "Handle k [N/m]",
                min=lo,
                max=hi,
                step=10.0,
                initial_value=self.handle_stiffness_n_per_m,
                hint="Drag a gizmo at a TCP: the arm is pulled with k (handle - TCP), clamped by the session.",
            )
            self.gui_handle_k.on_update(lambda ev: self._on_handle_k_changed(float(ev.target.value)))
            self.gui_show_frames = gui.add_checkbox(
                "Show absolute frames", False, hint="yellow: actual, green: desired"
            )
            self.gui_show_frames.on_update(lambda ev: self._set_frames_visible(bool(ev.target.value)))
        with gui.add_folder("Plots", order=50):
            names = list(session.robot.joint_names)
            self.gui_joint = gui.add_dropdown("Joint", names, initial_value=names[session.history_joint])
            self.gui_joint.on_update(lambda ev: self._on_joint_changed(str(ev.target.value)))
            self.gui_plot_errors = self._add_plot("Task errors [mm]", ("|e_abs|", "|e_rel|"))
            self.gui_plot_forces = self._add_plot(
                "Forces [N]", ("applied left", "applied right", "estimated left", "estimated right")
            )
            self.gui_plot_terms = self._add_plot("Torque terms [Nm]", SWITCH_NAMES)
        with gui.add_folder("Metrics", order=60):
            self.gui_metrics = gui.add_markdown("")

    def _switch_callback(self, name: str) -> Any:
        def on_update(event: viser.GuiEvent[viser.GuiCheckboxHandle]) -> None:
            self._on_switch_changed(name, bool(event.target.value))

        return on_update

    def _gain_callback(self, field: str) -> Any:
        def on_update(event: viser.GuiEvent[viser.GuiSliderHandle[float]]) -> None:
            self._on_gain_changed(field, float(event.target.value))

        return on_update

    def _add_plot(self, title: str, labels: tuple[str, ...]) -> viser.GuiUplotHandle:
        series: list[uplot.Series] = [{"label": "t [s]"}]
        series += [
            {"label": lab, "stroke": PLOT_COLOURS[i % len(PLOT_COLOURS)], "width": 1.5} for i, lab in enumerate(labels)
        ]
        data = tuple(np.zeros(2) if i else np.array([0.0, 0.02]) for i in range(len(labels) + 1))
        return self.server.gui.add_uplot(
            data,
            tuple(series),
            title=title,
            height=170,
            scales={"x": {"time": False}},
            legend={"show": True, "live": False},
        )

    def _set_frames_visible(self, visible: bool) -> None:
        for frame in self._abs_frames.values():
            frame.visible = visible

    # -- the update loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / UPDATE_HZ
        next_gui = next_plot = 0.0
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                session = self._state.session
                if session is None:  # still learning (or the session went away): the status only
                    if t0 >= next_gui:
                        self._update_status()
                        next_gui = t0 + 1.0 / GUI_SYNC_HZ
                elif not self._built.is_set():
                    self._build(session)
                else:
                    snap = session.snapshot()
                    self._update_frame(snap)
                    if t0 >= next_gui:
                        self._sync_gui(session, snap)
                        next_gui = t0 + 1.0 / GUI_SYNC_HZ
                    if t0 >= next_plot:
                        self._update_plots(session)
                        next_plot = t0 + 1.0 / PLOT_HZ
            except Exception:
                logger.exception("scene update failed")
                self._stop.wait(1.0)
            self._stop.wait(max(0.0, period - (time.monotonic() - t0)))

    def _update_status(self) -> None:
        self.gui_status.content = self._status_text()
        _assign(self.gui_progress, float(np.clip(100 * self._state.learning_progress, 0.0, 100.0)))

    def _update_frame(self, snap: Snapshot) -> None:
        """Poses, arrows, frames and idle handles from one snapshot (no node is created here)."""
        self._refresh_drags(snap)
        server = self.server
        with server.atomic():
            if snap.tick != self._last_pose_tick:
                self._last_pose_tick = snap.tick
                for name, frame in self.body_frames.items():
                    b = self._body_ids[name]
                    frame.position = snap.body_pos[b]
                    frame.wxyz = snap.body_quat[b]
                for i, arm in enumerate(ARMS):
                    for kind, forces, offset in (
                        ("applied", snap.applied_n, 0.0),
                        ("estimated", snap.estimated_n, ESTIMATED_ARROW_OFFSET_M),
                    ):
                        arrow = self._arrows[(arm, kind)]
                        show = float(np.linalg.norm(forces[i])) >= FORCE_HIDE_BELOW_N
                        if show:
                            arrow.points = force_arrow_points(snap.tcp_m[i], forces[i], side_offset_m=offset)
                        arrow.visible = show
                if self.gui_show_frames.value:
                    for kind, (p, R) in (("actual", snap.abs_pose), ("desired", snap.abs_pose_d)):
                        self._abs_frames[kind].position = p
                        self._abs_frames[kind].wxyz = vtf.SO3.from_matrix(R).wxyz
            connected = server.get_clients()  # a leaving client is dropped there before our callback runs
            with self._lock:
                idle = [
                    (handle, ARMS.index(arm))
                    for cid, handles in self._client_handles.items()
                    if cid in connected
                    for arm, handle in handles.items()
                    if (cid, arm) not in self._drags
                ]
            for handle, i in idle:
                handle.position = snap.tcp_m[i]

    def _sync_gui(self, session: SessionAPI, snap: Snapshot) -> None:
        """Show the session's switches/gains/state in the GUI (changes from the API or other tabs)."""
        now = time.time()

        def free(handle: viser.GuiInputHandle[Any]) -> bool:
            return now - handle.update_timestamp >= USER_EDIT_HOLD_S

        with self._syncing():
            for name, box in self.gui_switches.items():
                on = bool(getattr(snap.switches, name))
                if box.value != on and free(box):
                    _assign(box, on)
            for field, slider in self.gui_gains.items():
                gain = float(np.clip(getattr(snap.gains, field), slider.min, slider.max))
                if abs(float(slider.value) - gain) > 1e-9 and free(slider):
                    _assign(slider, gain)
            joint = session.robot.joint_names[session.history_joint]
            if self.gui_joint.value != joint and free(self.gui_joint):
                _assign(self.gui_joint, joint)
            if self.gui_translation.value != snap.vft_translation and free(self.gui_translation):
                _assign(self.gui_translation, snap.vft_translation)
        self.gui_pause.label = "Resume" if snap.paused else "Pause"
        self.gui_pause.icon = viser.Icon.PLAYER_PLAY if snap.paused else viser.Icon.PLAYER_PAUSE
        self.gui_trajectory.label = "Start trajectory" if not snap.playing else "Stop trajectory"
        self.gui_recording.label = "Stop recording" if snap.recording else "Start recording"
        self.gui_status.content = self._status_text()
        self.gui_metrics.content = self._metrics_text(session)

    @staticmethod
    def _metrics_text(session: SessionAPI) -> str:
        m = session.metrics()
        loop = m["loop"]
        lines = [
            "| | |",
            "|---|---|",
            f"| e_abs / e_rel | {1e3 * m['e_abs_m']:.1f} / {1e3 * m['e_rel_m']:.1f} mm |",
            f"| e_rel rotation | {np.rad2deg(m['e_rel_rot_rad']):.2f} deg |",
            f"| applied L / R | {m['applied_n'][0]:.1f} / {m['applied_n'][1]:.1f} N |",
            f"| estimated L / R | {m['estimated_n'][0]:.1f} / {m['estimated_n'][1]:.1f} N |",
            f"| loop | {loop['rate_hz']:.0f} Hz, lag p50 {loop['lag_p50_ms']:.2f} / p99 {loop['lag_p99_ms']:.2f} ms |",
            f"| overruns | {loop['overruns']:.0f} |",
            f"| state | {'paused' if m['paused'] else 'running'}, trajectory {'on' if m['playing'] else 'off'} |",
            f"| safety stop | {'**ACTIVE**' if m['safety_stop'] else 'no'} |",
            f"| recording | {m['recording'] or '-'} |",
        ]
        try:
            events = list(session.events)[-EVENTS_SHOWN:]
        except RuntimeError:  # mutated while copied; next time
            events = []
        if events:
            lines.append("\n**Last events**\n")
            lines += [f"- t={e['sim_t_s']:.1f} s, {e['kind']}: {e['message']}" for e in reversed(events)]
        return "\n".join(lines)

    def _update_plots(self, session: SessionAPI) -> None:
        h = session.history()
        if len(h["t_s"]) < 2:
            return
        n = int(PLOT_SECONDS * 50)
        t = np.asarray(h["t_s"][-n:], dtype=float)
        e_abs = 1e3 * np.asarray(h["e_abs_m"][-n:], dtype=float)
        e_rel = 1e3 * np.asarray(h["e_rel_m"][-n:], dtype=float)
        applied = np.asarray(h["applied_n"][-n:], dtype=float).reshape(-1, 2)
        estimated = np.asarray(h["estimated_n"][-n:], dtype=float).reshape(-1, 2)
        terms = np.asarray(h["terms_joint"][-n:], dtype=float).reshape(-1, 3)
        m = min(len(t), len(e_abs), len(e_rel), len(applied), len(estimated), len(terms))
        t = t[-m:]
        self.gui_plot_errors.data = (t, e_abs[-m:], e_rel[-m:])
        self.gui_plot_forces.data = (t, applied[-m:, 0], applied[-m:, 1], estimated[-m:, 0], estimated[-m:, 1])
        self.gui_plot_terms.data = (t, terms[-m:, 0], terms[-m:, 1], terms[-m:, 2])


def _assign(handle: Any, value: Any) -> None:
    """Set a GUI input's value (mypy reads viser's generic ``value`` property as read-only)."""
    handle.value = value


def _as_tuple(v: np.ndarray) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])
