"""MuJoCo to viser: a mesh per primitive geom, a frame per body, force arrows, the absolute frames, and
what makes a push visible: a label per arm, the line between the hands (coloured by the relative
error) and translucent white ghosts of the desired TCPs.

Everything is created once (``build_robot_nodes``); ``update_nodes`` only moves what exists, from one
snapshot. Nothing here reads or writes the simulation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import viser
import viser.transforms as vtf

from app.robot import ARMS, Arm
from app.server.geoms import geom_mesh, geom_rgba
from app.server.protocol import Snapshot

#: Length of a force arrow per newton [m/N]: 20 N is 0.3 m, beside the 0.25 m drag handle.
FORCE_ARROW_M_PER_N = 0.015
#: The estimated-force arrow is drawn this far beside the applied one (they are often equal) [m].
ESTIMATED_ARROW_OFFSET_M = 0.04
#: Both arrows end this far above the TCP, clear of the flange and of the line between the hands [m].
ARROW_LIFT_M = 0.07
#: Forces below this magnitude hide their arrow [N].
FORCE_HIDE_BELOW_N = 0.5
APPLIED_RGB = (150, 40, 230)  # purple: distinct from the gizmo axes (red, green, blue)
ESTIMATED_RGB = (0, 175, 175)  # teal
ABS_FRAME_RGB = {"actual": (240, 200, 0), "desired": (255, 255, 255)}  # the desired one white as the ghosts
#: The line between the hands, coloured by the relative error: charcoal at zero, amber, magenta from
#: HAND_LINE_RED_AT_M on. None of them is a gizmo axis's colour (red, green, blue), so during a push
#: along y the line does not look like the gizmo's y arrow.
HAND_LINE_RED_AT_M = 0.01
HAND_LINE_RGB = ((45, 45, 55), (235, 160, 0), (220, 0, 150))  # 0, half, full HAND_LINE_RED_AT_M
HAND_LINE_THICKNESS = 0.008
#: A node is moved in the browsers only when it moved by more than this [m] (or a component of its unit
#: quaternion by POSE_DEADBAND, about 0.01 degree): far below a pixel, while the held arms' sub-pixel
#: tremor, sent as it is, redraws every browser's scene (software WebGL: a whole core) 30 times a second.
POSE_DEADBAND_M = 1e-4
POSE_DEADBAND = 1e-4
#: The desired TCPs' ghosts: translucent white spheres, clear against the orange arms, the dark
#: payloads and the table, and in no gizmo's or force arrow's colour.
GHOST_RADIUS_M = 0.065  # wider than the payload, so it shows around the hand
GHOST_OPACITY = 0.55
GHOST_RGB = (255, 255, 255)
#: The drag handles: the TCP gizmos' size [m] and line width [px], thick enough to hit while the arms
#: move; a link's handle is a little smaller (it sits on the link, inside the arm's silhouette).
HANDLE_SCALE = 0.3
LINK_HANDLE_SCALE = 0.25
HANDLE_LINE_WIDTH = 7.0
#: Each arm's label floats this high above its base [m].
LABEL_HEIGHT_M = 0.85


def hand_line_rgb(e_rel_m: float) -> tuple[int, int, int]:
    """The colour of the line between the hands for a relative position error [m]: charcoal, amber, magenta."""
    s = float(np.clip(e_rel_m / HAND_LINE_RED_AT_M, 0.0, 1.0)) if np.isfinite(e_rel_m) else 1.0
    lo, hi, w = (0, 1, 2 * s) if s <= 0.5 else (1, 2, 2 * s - 1)
    a, b = np.array(HAND_LINE_RGB[lo], dtype=float), np.array(HAND_LINE_RGB[hi], dtype=float)
    r, g, bl = (round(v) for v in a + w * (b - a))
    return r, g, bl


def force_arrow_points(
    point_m: np.ndarray, force_n: np.ndarray, m_per_n: float = FORCE_ARROW_M_PER_N, side_offset_m: float = 0.0
) -> np.ndarray:
    """Start and end of a force arrow that pushes into a point (its head at the point).

    The drag handle sits at the TCP or, while dragged, beyond it in the force's direction, so an
    arrow ending at the TCP lies on the other side, beside the handle rather than under it.

    Args:
        point_m: where the force acts [m, world], shape (3,).
        force_n: the force [N, world], shape (3,).
        m_per_n: arrow length per newton [m/N].
        side_offset_m: shift of the whole arrow perpendicular to the force (and horizontal when
            possible) [m], so that two arrows of nearly equal forces are drawn side by side.

    Returns:
        Array of shape (1, 2, 3) [m], as viser's ``add_arrows`` expects.
    """
    head = np.asarray(point_m, dtype=float)
    f = np.asarray(force_n, dtype=float)
    if side_offset_m:
        side = np.cross(f, (0.0, 0.0, 1.0))
        if np.linalg.norm(side) < 1e-9 * max(1.0, float(np.linalg.norm(f))):
            side = np.array([0.0, 1.0, 0.0])  # a vertical (or zero) force
        head = head + side_offset_m * side / np.linalg.norm(side)
    return np.stack([head - m_per_n * f, head])[None].astype(np.float32)


def rgb255(rgba: np.ndarray) -> tuple[int, int, int]:
    r, g, b = (round(255 * float(np.clip(c, 0.0, 1.0))) for c in rgba[:3])
    return r, g, b


def add_geom(scene: viser.SceneApi, model: mujoco.MjModel, g: int, path: str) -> viser.MeshHandle | None:
    """Add one geom under path (a grid for a plane, a mesh for a primitive, nothing otherwise).

    Returns:
        The mesh's handle (None for a plane or a geom not drawn).
    """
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
            plane_color=rgb255(rgba * 1.6),
            plane_opacity=1.0,
            position=pos,
            wxyz=quat,
        )
        return None
    mesh = geom_mesh(int(model.geom_type[g]), model.geom_size[g])
    if mesh is None:
        return None
    return scene.add_mesh_simple(
        path,
        np.asarray(mesh.vertices, dtype=np.float32),
        np.asarray(mesh.faces, dtype=np.uint32),
        color=rgb255(rgba),
        opacity=float(rgba[3]) if rgba[3] < 1.0 else None,
        position=pos,
        wxyz=quat,
    )


@dataclass
class RobotNodes:
    """The scene nodes of the robot, created once.

    Attributes:
        body_frames: scene frame of every MuJoCo body that has geoms, by body name.
        body_ids: MuJoCo body id of each frame.
        arrows: the force arrows, by (arm, "applied" | "estimated").
        abs_frames: the actual and desired absolute frames.
        meshes: the scene meshes of each body, by body name (a click on one selects its link).
    """

    body_frames: dict[str, viser.FrameHandle] = field(default_factory=dict)
    body_ids: dict[str, int] = field(default_factory=dict)
    arrows: dict[tuple[Arm, str], viser.ArrowsHandle] = field(default_factory=dict)
    abs_frames: dict[str, viser.FrameHandle] = field(default_factory=dict)
    meshes: dict[str, list[viser.MeshHandle]] = field(default_factory=dict)
    labels: dict[Arm, viser.LabelHandle] = field(default_factory=dict)
    ghosts: dict[Arm, viser.IcosphereHandle] = field(default_factory=dict)
    hand_line: viser.LineSegmentsHandle | None = None
    last_tick: int = -1


def build_robot_nodes(scene: viser.SceneApi, model: mujoco.MjModel, snap: Snapshot) -> RobotNodes:
    """Every body, geom, arrow and absolute frame of the scene, at the pose of snap."""
    nodes = RobotNodes()
    for b in range(model.nbody):
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == b]
        if not geoms:
            continue
        name = model.body(b).name
        if b == 0:
            parent = "/world"
        else:
            parent = f"/robot/{name}"
            nodes.body_frames[name] = scene.add_frame(
                parent, show_axes=False, position=snap.body_pos[b], wxyz=snap.body_quat[b]
            )
            nodes.body_ids[name] = b
        for g in geoms:
            mesh = add_geom(scene, model, g, f"{parent}/{model.geom(g).name or f'geom{g}'}")
            if mesh is not None:
                nodes.meshes.setdefault(name, []).append(mesh)
    for arm in ARMS:
        for kind, rgb in (("applied", APPLIED_RGB), ("estimated", ESTIMATED_RGB)):
            nodes.arrows[(arm, kind)] = scene.add_arrows(
                f"/{arm}/force/{kind}",
                np.zeros((1, 2, 3), dtype=np.float32),
                rgb,
                shaft_radius=0.009,
                head_radius=0.025,
                head_length=0.055,
                visible=False,
            )
    for kind, colour in ABS_FRAME_RGB.items():
        nodes.abs_frames[kind] = scene.add_frame(
            f"/abs/{kind}", axes_length=0.12, axes_radius=0.005, origin_color=colour, visible=False
        )
    tcp_d = snap.tcp_d_m if snap.tcp_d_m is not None else snap.tcp_m
    for i, arm in enumerate(ARMS):
        base = snap.body_pos[model.body(f"{arm}/base").id]
        nodes.labels[arm] = scene.add_label(
            f"/labels/{arm}",
            f"{arm} arm",
            position=base + np.array([0.0, 0.0, LABEL_HEIGHT_M]),
            anchor="bottom-center",
            font_screen_scale=1.3,
        )
        nodes.ghosts[arm] = scene.add_icosphere(
            f"/{arm}/desired_tcp",
            radius=GHOST_RADIUS_M,
            color=GHOST_RGB,
            opacity=GHOST_OPACITY,
            cast_shadow=False,
            receive_shadow=False,
            position=tcp_d[i],
        )
    nodes.hand_line = scene.add_line_segments(
        "/hands/line", snap.tcp_m[None].astype(np.float32), hand_line_rgb(snap.e_rel_m), thickness=HAND_LINE_THICKNESS
    )
    return nodes


def update_nodes(nodes: RobotNodes, snap: Snapshot, show_abs_frames: bool) -> None:
    """Move the bodies, arrows and (when shown) absolute frames to snap (nothing when it is not new)."""
    if snap.tick == nodes.last_tick:
        return
    nodes.last_tick = snap.tick
    for name, frame in nodes.body_frames.items():
        b = nodes.body_ids[name]
        place(frame, snap.body_pos[b], snap.body_quat[b])
    for i, arm in enumerate(ARMS):
        for kind, forces, offset in (
            ("applied", snap.applied_n, 0.0),
            ("estimated", snap.estimated_n, ESTIMATED_ARROW_OFFSET_M),
        ):
            arrow = nodes.arrows[(arm, kind)]
            show = float(np.linalg.norm(forces[i])) >= FORCE_HIDE_BELOW_N
            if show:
                head = snap.tcp_m[i] + np.array([0.0, 0.0, ARROW_LIFT_M])
                set_line(arrow, force_arrow_points(head, forces[i], side_offset_m=offset))
            arrow.visible = show
    if snap.tcp_d_m is not None:
        for i, arm in enumerate(ARMS):
            place(nodes.ghosts[arm], snap.tcp_d_m[i])
    if nodes.hand_line is not None:
        set_hand_line(nodes.hand_line, snap.tcp_m, snap.e_rel_m)
    if show_abs_frames:
        for kind, (p, R) in (("actual", snap.abs_pose), ("desired", snap.abs_pose_d)):
            place(nodes.abs_frames[kind], p, vtf.SO3.from_matrix(R).wxyz)


def place(node: viser.SceneNodeHandle, position: np.ndarray, wxyz: np.ndarray | None = None) -> None:
    """Move a scene node to position [m] (and orientation wxyz), each only beyond its deadband (POSE_DEADBAND_M)."""
    if np.abs(position - node.position).max() > POSE_DEADBAND_M:
        node.position = position
    if wxyz is not None and np.abs(wxyz - node.wxyz).max() > POSE_DEADBAND:
        node.wxyz = wxyz


def set_line(line: viser.LineSegmentsHandle | viser.ArrowsHandle, points: np.ndarray) -> None:
    """Give line segments (or arrows) new end points (segments, 2, 3) [m], once one moved beyond POSE_DEADBAND_M."""
    if points.shape != line.points.shape or np.abs(points - line.points).max() > POSE_DEADBAND_M:
        line.points = points.astype(np.float32)


def set_hand_line(line: viser.LineSegmentsHandle, tcp_m: np.ndarray, e_rel_m: float) -> None:
    """The line between the hands (2, 3) [m], coloured by the relative error (hand_line_rgb); both sent
    only when they change (set_line)."""
    set_line(line, tcp_m[None])
    rgb = np.array(hand_line_rgb(e_rel_m), dtype=np.uint8)
    if not np.array_equal(np.asarray(line.colors).reshape(-1, 3)[0], rgb):
        line.colors = np.broadcast_to(rgb, (1, 2, 3)).copy()


def set_abs_frames_visible(nodes: RobotNodes, visible: bool) -> None:
    for frame in nodes.abs_frames.values():
        frame.visible = visible
