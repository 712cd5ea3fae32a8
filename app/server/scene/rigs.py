"""Compare mode in the scene: every follower rig drawn beside the main one (or overlaid as a ghost).

The main rig is the scene's robot (app.server.scene.meshes), with its drag handles. Each other rig of
``Snapshot.rigs`` gets its own arm meshes under a root frame ``/rigs/NAME``, placed RIG_SPACING_M
along -y per rig (to the right of the main rig on the initial camera) or, with the "overlay" toggle,
on the main rig as a translucent ghost; a label with its variant; and its own line between the
hands, coloured by its relative error as the main rig's is. A panel folder says what compare mode
does and shows a live Table I: the largest errors during the last push beside the paper's.
Everything is built once for a set of rigs; ``update`` only moves what exists. When compare mode is
switched (the snapshot's rigs change), the scene thread removes these nodes (remove_rig_nodes) and
builds the new rigs' (app.server.scene.server).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import viser

from app.robot import ARMS
from app.server.protocol import RigState, Snapshot
from app.server.scene.meshes import LABEL_HEIGHT_M, add_geom, hand_line_rgb, place, set_hand_line

#: Side by side: each follower this much further along -y than the one before [m] (the arms span 0.8 m).
RIG_SPACING_M = 1.25
#: Overlaid, the followers are drawn this opaque (and fully opaque side by side).
GHOST_OPACITY = 0.3
#: The rigs' labels float this high above their bases [m] (above the arms' labels).
RIG_LABEL_HEIGHT_M = LABEL_HEIGHT_M + 0.35
#: The panel's explanation of compare mode.
COMPARE_HELP = (
    "**Compare mode**: every rig runs its own controller from the same start, in lockstep. "
    "A scripted push acts on every rig. Dragging a handle of the main rig computes its spring force "
    "once, on the main rig, and applies that same world force at every rig's TCP. Reset, pause and "
    "the trajectory buttons act on all rigs."
)


def rig_offset_m(k: int, overlay: bool) -> np.ndarray:
    """Where follower k (1, 2, ...) is drawn relative to the main rig [m]."""
    return np.zeros(3) if overlay else np.array([0.0, -RIG_SPACING_M * k, 0.0])


def rig_label(r: RigState, main: bool) -> str:
    text = f"{r.name}" if r.variant == r.name else f"{r.name} ({r.variant or 'custom switches'})"
    return f"{text}: main rig, drag here" if main else text


def table_markdown(rigs: tuple[RigState, ...]) -> str:
    """The live Table I: each rig's largest errors during the last push, beside the paper's [mm]."""

    def mm(v: float | None) -> str:
        return "/" if v is None else f"{1e3 * v:.1f}"

    if not rigs or rigs[0].pushes == 0:
        return "**Last push**: none yet. Push (or drag the main rig) to fill the table."
    lines = [
        f"**Last push** (#{rigs[0].pushes}): largest errors [mm], the paper's in brackets",
        "",
        "| rig | abs | rel | hands | force [N] |",
        "|---|---|---|---|---|",
    ]
    for r in rigs:
        p, row = r.last_push, r.paper or {}
        lines.append(
            f"| {r.name} | {mm(p.e_abs_max_m)} ({mm(row.get('abs_error_m'))}) "
            f"| {mm(p.e_rel_max_m)} ({mm(row.get('rel_error_m'))}) | {mm(p.hand_distance_error_max_m)} "
            f"| {p.applied_max_n:.1f} |"
        )
    return "\n".join(lines)


@dataclass
class RigNodes:
    """The scene nodes of the follower rigs (and the main rig's label), created once."""

    roots: list[viser.FrameHandle] = field(default_factory=list)
    frames: list[dict[int, viser.FrameHandle]] = field(default_factory=list)
    meshes: list[list[viser.MeshHandle]] = field(default_factory=list)
    lines: list[viser.LineSegmentsHandle] = field(default_factory=list)
    labels: list[viser.LabelHandle] = field(default_factory=list)
    folder: viser.GuiFolderHandle | None = None
    overlay: viser.GuiCheckboxHandle | None = None
    table: viser.GuiMarkdownHandle | None = None
    shown_overlay: bool = False
    last_tick: int = -1
    built_for: tuple[str, ...] = ()  # the rigs these nodes show, the main one first (rig_names)

    @property
    def active(self) -> bool:
        return self.table is not None


def rig_names(snap: Snapshot) -> tuple[str, ...]:
    """The rigs a snapshot has, by name, as RigNodes.built_for holds them (empty for fewer than two: one
    rig draws no follower)."""
    return tuple(r.name for r in snap.rigs) if len(snap.rigs) >= 2 else ()


def arm_bodies(model: mujoco.MjModel) -> list[int]:
    """The bodies of both arms that have geoms (what a follower rig draws)."""
    with_geoms = set(int(b) for b in model.geom_bodyid)
    return [b for b in range(1, model.nbody) if b in with_geoms and model.body(b).name.split("/")[0] in ARMS]


def build_rig_nodes(server: viser.ViserServer, model: mujoco.MjModel, snap: Snapshot) -> RigNodes:
    """The followers' meshes, labels and hand lines, and the compare panel (nothing without rigs)."""
    nodes = RigNodes(built_for=rig_names(snap))
    if not nodes.built_for:
        return nodes
    scene = server.scene
    bases = np.array([snap.body_pos[model.body(f"{arm}/base").id] for arm in ARMS])
    label_at = bases.mean(axis=0) + np.array([0.0, 0.0, RIG_LABEL_HEIGHT_M])
    nodes.labels.append(
        scene.add_label("/rigs/main/label", rig_label(snap.rigs[0], True), position=label_at, anchor="bottom-center")
    )
    bodies = arm_bodies(model)
    for k, r in enumerate(snap.rigs[1:], start=1):
        root = scene.add_frame(f"/rigs/{r.name}", show_axes=False, position=rig_offset_m(k, False))
        frames, meshes = {}, []
        for g in np.flatnonzero(model.geom_bodyid == 0):  # the world's geoms but the floor: the table
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
                continue
            table = add_geom(scene, model, int(g), f"/rigs/{r.name}/world/g{g}")
            if table is not None:
                meshes.append(table)
        for b in bodies:
            frame = scene.add_frame(
                f"/rigs/{r.name}/{model.body(b).name}", show_axes=False, position=r.body_pos[b], wxyz=r.body_quat[b]
            )
            frames[b] = frame
            for g in np.flatnonzero(model.geom_bodyid == b):
                mesh = add_geom(scene, model, int(g), f"/rigs/{r.name}/{model.body(b).name}/g{g}")
                if mesh is not None:
                    meshes.append(mesh)
        nodes.roots.append(root)
        nodes.frames.append(frames)
        nodes.meshes.append(meshes)
        nodes.lines.append(
            scene.add_line_segments(
                f"/rigs/{r.name}/hands", r.tcp_m[None].astype(np.float32), hand_line_rgb(r.e_rel_m), thickness=0.008
            )
        )
        nodes.labels.append(
            scene.add_label(f"/rigs/{r.name}/label", rig_label(r, False), position=label_at, anchor="bottom-center")
        )
    nodes.folder = server.gui.add_folder("Compare rigs", order=5)
    with nodes.folder:
        server.gui.add_markdown(COMPARE_HELP)
        nodes.overlay = server.gui.add_checkbox(
            "Overlay as ghosts", False, hint="draw the other rigs on the main one, translucent, instead of beside it"
        )
        nodes.table = server.gui.add_markdown(table_markdown(snap.rigs))
    return nodes


def remove_rig_nodes(nodes: RigNodes) -> None:
    """Remove what build_rig_nodes made: every follower's root (its frames, meshes, hand line and label
    go with it), the main rig's label and the compare panel."""
    for root in nodes.roots:
        root.remove()
    if nodes.labels:
        nodes.labels[0].remove()
    if nodes.folder is not None:
        nodes.folder.remove()


def update_rig_nodes(nodes: RigNodes, snap: Snapshot, table: bool) -> None:
    """Move the followers to snap (nothing when it is not new); the table too when asked."""
    if not nodes.active or snap.tick == nodes.last_tick or len(snap.rigs) != len(nodes.roots) + 1:
        return
    nodes.last_tick = snap.tick
    overlay = bool(nodes.overlay.value) if nodes.overlay is not None else False
    if overlay != nodes.shown_overlay:
        nodes.shown_overlay = overlay
        for k, (root, meshes) in enumerate(zip(nodes.roots, nodes.meshes, strict=True), start=1):
            root.position = rig_offset_m(k, overlay)
            for mesh in meshes:
                mesh.opacity = GHOST_OPACITY if overlay else None
        for label in nodes.labels[1:]:
            label.visible = not overlay
    for r, frames, line in zip(snap.rigs[1:], nodes.frames, nodes.lines, strict=True):
        for b, frame in frames.items():
            place(frame, r.body_pos[b], r.body_quat[b])
        set_hand_line(line, r.tcp_m, r.e_rel_m)
    if table and nodes.table is not None:
        nodes.table.content = table_markdown(snap.rigs)


def framing_points(points_m: np.ndarray, n_rigs: int) -> np.ndarray:
    """The points the initial camera frames: the main rig's and those of every rig beside it."""
    return np.vstack([points_m + rig_offset_m(k, False) for k in range(max(n_rigs, 1))])
