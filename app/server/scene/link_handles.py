"""Drag any link: click a link of an arm in the scene to put a handle where you clicked, then drag the
handle to pull that point of the link (as MuJoCo's viewer perturbs any body).

The click's ray is intersected with the link's geoms at the pose of the latest snapshot, which gives
the point in the link's own frame. Each browser has at most one link handle (a translation gizmo in
its own ``client.scene``, like the TCP handles of app.server.scene.handles, under the loop's client
name ``viser-<id>/link``); clicking another link moves it there. While the handle is dragged the scene sends the loop
``SetHandle(client, body, point_body_m, target_world_m, stiffness_n_per_m)``: the loop computes the
spring force ``k (target - p_world(point))`` every tick from that tick's pose, clamps it and applies it
at the point. The drag's end sends ``ReleaseHandle(client, body)``. An idle handle follows its point.

The commands are the loop's (app.server.protocol); a server whose loop does not know them yet says
so in a notification instead of placing a handle.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
import viser

from app.robot import ARMS
from app.server import protocol
from app.server.geoms import body_meshes
from app.server.protocol import Command, Snapshot
from app.server.scene.handles import client_name, submit_quietly
from app.server.scene.meshes import HANDLE_LINE_WIDTH, LINK_HANDLE_SCALE, place
from app.server.state import ServerState

log = logging.getLogger(__name__)

#: Rays closer than this to a triangle's plane count as parallel to it.
RAY_EPS = 1e-12


def link_client(client_id: int) -> str:
    """The loop's name for a browser's link handle: apart from its TCP handles, which may hold the same
    body (the flange), so neither replaces the other's spring."""
    return f"{client_name(client_id)}/link"


def draggable(body_name: str) -> bool:
    """Whether a body is a link a user may drag: the moving links of an arm and the payload."""
    arm, _, part = body_name.partition("/")
    return arm in ARMS and (part.startswith("link") or part == "payload")


def ray_mesh_distance(
    origin: np.ndarray, direction: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> float | None:
    """Distance along a ray to the nearest triangle it hits (Moller-Trumbore), None if it misses.

    Args:
        origin: the ray's start, shape (3,).
        direction: the ray's direction (any length; the distance is in its units), shape (3,).
        vertices: (n, 3) points; faces: (m, 3) vertex indices.
    """
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    e1, e2 = b - a, c - a
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > RAY_EPS
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ direction) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > 0.0)
    return float(t[hit].min()) if np.any(hit) else None


@dataclass(frozen=True)
class LinkShape:
    """A body's geoms as one triangle mesh in the body's frame."""

    body: int
    name: str
    vertices: np.ndarray
    faces: np.ndarray


def link_shapes(model: mujoco.MjModel) -> dict[str, LinkShape]:
    """The draggable bodies' shapes, by body name."""
    out: dict[str, LinkShape] = {}
    for b in range(model.nbody):
        name = model.body(b).name
        if not draggable(name):
            continue
        verts, faces, offset = [], [], 0
        for g, mesh in body_meshes(model, b):
            R = np.empty(9)
            mujoco.mju_quat2Mat(R, model.geom_quat[g])
            verts.append(np.asarray(mesh.vertices) @ R.reshape(3, 3).T + model.geom_pos[g])
            faces.append(np.asarray(mesh.faces) + offset)
            offset += len(mesh.vertices)
        if verts:
            out[name] = LinkShape(b, name, np.concatenate(verts), np.concatenate(faces))
    return out


def _rotation(wxyz: np.ndarray) -> np.ndarray:
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(wxyz, dtype=float))
    return R.reshape(3, 3)


def clicked_point(
    shape: LinkShape, body_pos: np.ndarray, body_quat: np.ndarray, ray_origin: np.ndarray, ray_direction: np.ndarray
) -> np.ndarray:
    """Where a click's ray meets a link, in the link's frame [m].

    A ray that grazes past every triangle (a click on the silhouette's edge) takes the point of the
    ray nearest to the link's origin instead.
    """
    R = _rotation(body_quat)
    o = R.T @ (np.asarray(ray_origin, dtype=float) - body_pos)
    d = R.T @ np.asarray(ray_direction, dtype=float)
    t = ray_mesh_distance(o, d, shape.vertices, shape.faces)
    if t is None:
        t = max(0.0, float(-(o @ d) / (d @ d)))
    return o + t * d


def world_point(body_pos: np.ndarray, body_quat: np.ndarray, point_body_m: np.ndarray) -> np.ndarray:
    """A point of a body in the world [m]."""
    return body_pos + _rotation(body_quat) @ point_body_m


def set_handle_command(
    client: str, body: str, point_body_m: np.ndarray, target_world_m: np.ndarray, k_n_per_m: float
) -> Command | None:
    """The loop's SetHandle for this drag (None while the loop has no such command)."""
    cls: Any = getattr(protocol, "SetHandle", None)
    if cls is None:
        return None
    point = tuple(float(v) for v in point_body_m)
    target = tuple(float(v) for v in target_world_m)
    command: Command = cls(
        client=client, body=body, point_body_m=point, target_world_m=target, stiffness_n_per_m=float(k_n_per_m)
    )
    return command


def release_handle_command(client: str, body: str) -> Command | None:
    """The loop's ReleaseHandle (None while the loop has no such command)."""
    cls: Any = getattr(protocol, "ReleaseHandle", None)
    if cls is None:
        return None
    command: Command = cls(client=client, body=body)
    return command


@dataclass
class _Handle:
    body: str
    point_body_m: np.ndarray
    gizmo: viser.TransformControlsHandle
    dragging: bool = False


class LinkHandles:
    """Every browser's link handle (see the module docstring)."""

    def __init__(self, state: ServerState, stiffness_of: Callable[[int], float]) -> None:
        self._state = state
        self._stiffness_of = stiffness_of
        self._lock = threading.RLock()
        self._shapes: dict[str, LinkShape] = {}
        self._handles: dict[int, _Handle] = {}

    def attach(self, model: mujoco.MjModel, meshes: dict[str, list[Any]]) -> None:
        """Make the draggable links' meshes clickable (meshes: body name -> its scene mesh handles)."""
        self._shapes = link_shapes(model)
        for name, handles in meshes.items():
            if name not in self._shapes:
                continue
            for mesh in handles:
                mesh.on_click(self._click_callback(name))

    def _click_callback(self, body: str) -> Any:
        def on_click(event: viser.SceneNodePointerEvent[Any]) -> None:
            self.on_click(event.client, body, np.array(event.ray_origin), np.array(event.ray_direction))

        return on_click

    def on_click(
        self, client: viser.ClientHandle, body: str, ray_origin: np.ndarray, ray_direction: np.ndarray
    ) -> np.ndarray | None:
        """A click on a link: put this client's handle at the clicked point (returned, in the body's frame)."""
        session = self._state.session
        shape = self._shapes.get(body)
        if session is None or shape is None:
            return None
        if set_handle_command("probe", body, np.zeros(3), np.zeros(3), 0.0) is None:
            client.add_notification(
                "Dragging a link is not available",
                "This server's control loop has no SetHandle command yet; drag the TCP handles instead.",
                auto_close_seconds=6.0,
            )
            return None
        snap = session.snapshot()
        point = clicked_point(shape, snap.body_pos[shape.body], snap.body_quat[shape.body], ray_origin, ray_direction)
        where = world_point(snap.body_pos[shape.body], snap.body_quat[shape.body], point)
        with self._lock:
            old = self._handles.pop(client.client_id, None)
            if old is not None:
                self._release(client.client_id, old)
                old.gizmo.remove()
            gizmo = client.scene.add_transform_controls(
                "/links/handle",
                scale=LINK_HANDLE_SCALE,
                line_width=HANDLE_LINE_WIDTH,
                disable_rotations=True,
                depth_test=False,
                position=where,
            )
            handle = _Handle(body, point, gizmo)
            self._handles[client.client_id] = handle
        client_id = client.client_id

        def on_update(_: viser.TransformControlsEvent) -> None:
            self._pull(client_id)

        gizmo.on_drag_start(lambda _: self._set_dragging(client_id, True))
        gizmo.on_update(on_update)
        gizmo.on_drag_end(lambda _: self._end(client_id))
        client.add_notification(
            f"Handle on {body}", "Drag its arrows to pull this point of the link.", auto_close_seconds=3.0
        )
        return point

    def _set_dragging(self, client_id: int, on: bool) -> None:
        with self._lock:
            handle = self._handles.get(client_id)
            if handle is not None:
                handle.dragging = on

    def _pull(self, client_id: int) -> Command | None:
        """The handle moved: send the spring's target (the gizmo's position)."""
        session = self._state.session
        with self._lock:
            handle = self._handles.get(client_id)
            if session is None or handle is None:
                return None
            handle.dragging = True
            target = np.asarray(handle.gizmo.position, dtype=float)
            if not np.all(np.isfinite(target)):
                self._release(client_id, handle)
                return None
            command = set_handle_command(
                link_client(client_id), handle.body, handle.point_body_m, target, self._stiffness_of(client_id)
            )
        if command is not None:
            submit_quietly(session, command)
        return command

    def _end(self, client_id: int) -> None:
        with self._lock:
            handle = self._handles.get(client_id)
            if handle is not None:
                handle.dragging = False
                self._release(client_id, handle)

    def _release(self, client_id: int, handle: _Handle) -> None:
        session = self._state.session
        command = release_handle_command(link_client(client_id), handle.body)
        if session is not None and command is not None:
            submit_quietly(session, command)

    def refresh(self, snap: Snapshot, connected: set[int]) -> None:
        """Idle handles follow their point (a dragged one stays under the mouse)."""
        with self._lock:
            for client_id, handle in self._handles.items():
                if handle.dragging or client_id not in connected:
                    continue
                b = self._shapes[handle.body].body
                place(handle.gizmo, world_point(snap.body_pos[b], snap.body_quat[b], handle.point_body_m))

    def on_disconnect(self, client_id: int) -> None:
        with self._lock:
            handle = self._handles.pop(client_id, None)
            if handle is not None:
                self._release(client_id, handle)

    def release_all(self) -> None:
        with self._lock:
            for client_id, handle in list(self._handles.items()):
                self._release(client_id, handle)
            self._handles.clear()
