"""Exports of a run log: its events, an MCAP file for Foxglove and a figure (PNG), from the CSV and metadata.

Nothing here needs the server: ``RunTable.from_csv(csv_bytes, meta)`` reads what ``/api/runs/{run_id}/csv``
serves (columns as in app.server.columns), and the exports are pure functions of that table.

MCAP channels (JSON messages; Foxglove's well-known schema names where one fits, so its panels
recognise them):

=========================  ==========================  =============================================
topic                      schema                      content, per row unless noted
=========================  ==========================  =============================================
/joint_states              sensor_msgs/JointState      q, qd, tau_measured (as position, velocity, effort)
/joint_states/desired      sensor_msgs/JointState      q_d, qd_d, tau_u (the commanded torque as effort)
/torques                   bimanual_cmp.TorqueTerms    tau_rec, tau_biman, tau_vft, tau_ff, tau_u, tau_measured
/tf                        foxglove.FrameTransforms    world -> {arm}_tcp (measured pose), world -> {arm}_tcp_desired
                                                       (desired position; the log has no desired orientation)
/forces/{kind}/{arm}       foxglove.Vector3            applied or estimated force [N, world]
/forces/markers            foxglove.SceneUpdate        both kinds as arrows at the TCPs (the 3D panel)
/errors                    bimanual_cmp.TaskErrors     e_abs, e_rel (6 each), their position norms, hands' distance
/controller                bimanual_cmp.ControllerState switches, variant, force translation, gains, flags
/events                    foxglove.Log                one message per event (see run_events), not per row
=========================  ==========================  =============================================

Message times are the run's start (``started_utc`` in the metadata) plus the row's ``t_s``.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import IO, TYPE_CHECKING, Any, NamedTuple

import numpy as np

from app import __version__
from app.control import VFT_TRANSLATIONS, Switches, variant_of
from app.errors import InputError, StorageError
from app.robot import ARMS
from app.server.columns import AXES, GAIN_NAMES, QUATERNION, SWITCH_NAMES, parse_name
from app.server.events import (
    drag_message,
    gain_message,
    push_flag_message,
    switch_message,
    translation_message,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: Arrow length per newton in the MCAP's 3D markers [m/N] (20 N: 0.2 m).
MARKER_M_PER_N = 0.01
#: Forces below this magnitude get no arrow [N] (the estimate is rarely exactly 0).
MARKER_HIDE_BELOW_N = 0.5
#: RGBA of the applied and the estimated force arrows (as in the live scene: purple, teal).
MARKER_RGBA = {"applied_n": (0.59, 0.16, 0.9, 1.0), "estimated_n": (0.0, 0.69, 0.69, 1.0)}
#: Foxglove's log levels.
LOG_INFO, LOG_WARNING = 2, 3


# -- the table -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunTable:
    """A run log read back: its column names, values (rows x columns) and metadata."""

    names: tuple[str, ...]
    values: np.ndarray
    meta: dict[str, Any]

    @classmethod
    def from_csv(cls, data: bytes, meta: dict[str, Any] | None = None) -> RunTable:
        """Read a run log's CSV (header line, then numbers).

        Raises:
            InputError: the data is not a run log (no header, ragged or non-numeric rows).
        """
        text = data.decode("utf-8", errors="strict")
        header, _, body = text.partition("\n")
        names = tuple(header.strip().split(","))
        if not header.strip() or "t_s" not in names:
            raise InputError("not a run log: the first line is not a header with t_s")
        rows = [line.split(",") for line in body.splitlines() if line.strip()]
        for k, row in enumerate(rows):
            if len(row) != len(names):
                raise InputError(f"not a run log: row {k + 1} has {len(row)} values, the header {len(names)} columns")
        try:
            values = np.array(rows, dtype=float).reshape(len(rows), len(names))
        except ValueError as exc:
            raise InputError(f"not a run log: a row is not numbers ({exc})") from exc
        return cls(names, values, dict(meta or {}))

    @property
    def rows(self) -> int:
        return int(self.values.shape[0])

    @property
    def run_id(self) -> str:
        return str(self.meta.get("run_id", "run"))

    def has(self, name: str) -> bool:
        return name in self.names

    def col(self, name: str) -> np.ndarray:
        """One column by name.

        Raises:
            StorageError: the log has no such column (a log written before that column existed).
        """
        try:
            return self.values[:, self.names.index(name)]
        except ValueError:
            raise StorageError(
                f"the run log {self.run_id} has no column {name!r} (recorded by an older version?)"
            ) from None

    def cols(self, names: Sequence[str]) -> np.ndarray:
        """Several columns, rows x len(names)."""
        return np.stack([self.col(n) for n in names], axis=1) if names else np.zeros((self.rows, 0))

    @property
    def joint_names(self) -> list[str]:
        """The joints, in log order (from the q[...] columns)."""
        out = []
        for name in self.names:
            key, index, part = parse_name(name)
            if key == "q" and index is not None and part is None:
                out.append(index)
        return out

    def joint_group(self, key: str) -> np.ndarray:
        """A per-joint quantity (e.g. "tau_rec"), rows x joints."""
        return self.cols([f"{key}[{j}]" for j in self.joint_names])

    def arm_vectors(self, key: str, parts: Sequence[str] = AXES) -> np.ndarray:
        """A per-arm vector quantity (e.g. "applied_n"), rows x arms x parts."""
        return np.stack([self.cols([f"{key}[{a}].{p}" for p in parts]) for a in ARMS], axis=1)

    def task(self, key: str) -> np.ndarray:
        """A task error ("e_abs" or "e_rel"), rows x 6."""
        return self.cols([f"{key}.{c}" for c in ("x", "y", "z", "rx", "ry", "rz")])

    def start_ns(self) -> int:
        """The run's start as Unix time [ns] (0 if the metadata has none)."""
        started = self.meta.get("started_utc")
        if not started:
            return 0
        return int(datetime.fromisoformat(str(started)).timestamp() * 1e9)


# -- events ----------------------------------------------------------------------------------------
class RunEvent(NamedTuple):
    """Something that changed between two rows of a run log."""

    t_s: float
    kind: str
    message: str
    level: int = LOG_INFO


def _flag_events(table: RunTable, name: str, kind: str, on: str, off: str, level: int = LOG_INFO) -> list[RunEvent]:
    if not table.has(name) or table.rows == 0:
        return []
    v, t = table.col(name) > 0.5, table.col("t_s")
    out = [RunEvent(float(t[0]), kind, on, level)] if v[0] else []
    for i in np.flatnonzero(v[1:] != v[:-1]) + 1:
        out.append(RunEvent(float(t[i]), kind, on if v[i] else off, level))
    return out


def _changes(table: RunTable, name: str) -> Iterator[tuple[float, float, float]]:
    """(t_s, before, after) at every row where a column changes value."""
    if not table.has(name) or table.rows < 2:
        return
    v, t = table.col(name), table.col("t_s")
    for i in np.flatnonzero(v[1:] != v[:-1]) + 1:
        yield float(t[i]), float(v[i - 1]), float(v[i])


def run_events(table: RunTable) -> list[RunEvent]:
    """The run's events, in time order: drags, scripted pushes, switch, translation and gain changes,
    resets, safety stops and trajectory stops, each read from the change of its column."""
    events: list[RunEvent] = []
    for arm in ARMS:
        events += _flag_events(table, f"drag_on[{arm}]", "drag", drag_message(arm, True), drag_message(arm, False))
        on, off = push_flag_message(arm, True), push_flag_message(arm, False)
        events += _flag_events(table, f"push_on[{arm}]", "push", on, off)
    for name in SWITCH_NAMES:
        for t, _, after in _changes(table, f"{name}_on"):
            events.append(RunEvent(t, "switch", switch_message(name, after > 0.5)))
    for t, before, after in _changes(table, "vft_translation"):
        events.append(RunEvent(t, "translation", translation_message(_translation(before), _translation(after))))
    for name in GAIN_NAMES:
        for t, before, after in _changes(table, name):
            events.append(RunEvent(t, "gains", gain_message(name, before, after)))
    for t, _, after in _changes(table, "episode"):
        events.append(RunEvent(t, "reset", f"reset: episode {after:g} starts", LOG_WARNING))
    events += _flag_events(table, "safety_stop", "safety_stop", "safety stop", "safety stop released", LOG_WARNING)
    for t, _, after in _changes(table, "playing"):
        events.append(RunEvent(t, "trajectory", "trajectory plays" if after > 0.5 else "trajectory stopped"))
    return sorted(events, key=lambda e: e.t_s)


def _translation(code: float) -> str:
    i = round(code)
    return VFT_TRANSLATIONS[i] if 0 <= i < len(VFT_TRANSLATIONS) else f"code {code:g}"


# -- MCAP ------------------------------------------------------------------------------------------
def _obj(props: dict[str, Any], title: str) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props}


_NUM: dict[str, Any] = {"type": "number"}
_NUMS: dict[str, Any] = {"type": "array", "items": {"type": "number"}}
_TIME = _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}}, "time")
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, "foxglove.Vector3")
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}, "foxglove.Quaternion")
_POSE = _obj({"position": _VEC3, "orientation": _QUAT}, "foxglove.Pose")
_COLOR = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}, "foxglove.Color")
_FRAME_TRANSFORM = _obj(
    {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
    "foxglove.FrameTransform",
)
_ARROW = _obj(
    {
        "pose": _POSE,
        "shaft_length": _NUM,
        "shaft_diameter": _NUM,
        "head_length": _NUM,
        "head_diameter": _NUM,
        "color": _COLOR,
    },
    "foxglove.ArrowPrimitive",
)
_ENTITY = _obj(
    {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _TIME,
        "frame_locked": {"type": "boolean"},
        "arrows": {"type": "array", "items": _ARROW},
    },
    "foxglove.SceneEntity",
)
#: schema name -> JSON schema (the parts of Foxglove's schemas these messages use, and our own).
SCHEMAS: dict[str, dict[str, Any]] = {
    "sensor_msgs/JointState": _obj(
        {
            "header": _obj({"stamp": _TIME, "frame_id": {"type": "string"}}, "header"),
            "name": {"type": "array", "items": {"type": "string"}},
            "position": _NUMS,
            "velocity": _NUMS,
            "effort": _NUMS,
        },
        "sensor_msgs/JointState",
    ),
    "bimanual_cmp.TorqueTerms": _obj(
        {"name": {"type": "array", "items": {"type": "string"}}}
        | {k: _NUMS for k in ("tau_rec", "tau_biman", "tau_vft", "tau_ff", "tau_u", "tau_measured")},
        "bimanual_cmp.TorqueTerms",
    ),
    "foxglove.FrameTransforms": _obj(
        {"transforms": {"type": "array", "items": _FRAME_TRANSFORM}}, "foxglove.FrameTransforms"
    ),
    "foxglove.Vector3": _VEC3,
    "foxglove.SceneUpdate": _obj(
        {"deletions": {"type": "array"}, "entities": {"type": "array", "items": _ENTITY}}, "foxglove.SceneUpdate"
    ),
    "bimanual_cmp.TaskErrors": _obj(
        {"e_abs": _NUMS, "e_rel": _NUMS, "e_abs_m": _NUM, "e_rel_m": _NUM}
        | {"hand_distance_m": _NUM, "hand_distance_d_m": _NUM},
        "bimanual_cmp.TaskErrors",
    ),
    "bimanual_cmp.ControllerState": _obj(
        {
            "switches": _obj({n: {"type": "boolean"} for n in SWITCH_NAMES}, "switches"),
            "variant": {"type": ["string", "null"]},
            "vft_translation": {"type": "string"},
            "gains": _obj({n: _NUM for n in GAIN_NAMES}, "gains"),
            "episode": {"type": "integer"},
            "safety_stop": {"type": "boolean"},
            "playing": {"type": "boolean"},
        },
        "bimanual_cmp.ControllerState",
    ),
    "foxglove.Log": _obj(
        {
            "timestamp": _TIME,
            "level": {"type": "integer", "minimum": 0, "maximum": 5},
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
        "foxglove.Log",
    ),
}


def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _xyz(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat_xyzw(wxyz: np.ndarray) -> dict[str, float]:
    return {"x": float(wxyz[1]), "y": float(wxyz[2]), "z": float(wxyz[3]), "w": float(wxyz[0])}


def arrow_orientation(direction: np.ndarray) -> np.ndarray:
    """The unit quaternion (w, x, y, z) turning +x onto a direction (Foxglove's arrows point along +x)."""
    d = np.asarray(direction, dtype=float)
    n = float(np.linalg.norm(d))
    if n == 0.0:
        return np.array([1.0, 0.0, 0.0, 0.0])
    d = d / n
    c = float(d[0])  # cos of the angle between +x and d
    if c < -1.0 + 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])  # half a turn about z
    axis = np.array([0.0, -d[2], d[1]])  # +x cross d
    q = np.array([1.0 + c, *axis])  # the half-way quaternion, normalised
    return q / float(np.linalg.norm(q))


def mcap_channels(table: RunTable) -> dict[str, str]:
    """topic -> schema name of the MCAP file written for this table."""
    topics = {
        "/joint_states": "sensor_msgs/JointState",
        "/joint_states/desired": "sensor_msgs/JointState",
        "/torques": "bimanual_cmp.TorqueTerms",
        "/tf": "foxglove.FrameTransforms",
    }
    topics |= {f"/forces/{kind}/{arm}": "foxglove.Vector3" for kind in ("applied", "estimated") for arm in ARMS}
    topics |= {
        "/forces/markers": "foxglove.SceneUpdate",
        "/errors": "bimanual_cmp.TaskErrors",
        "/controller": "bimanual_cmp.ControllerState",
        "/events": "foxglove.Log",
    }
    return topics


def _tcp_transforms(stamp: dict[str, int], tcp: np.ndarray, quat: np.ndarray, tcp_d: np.ndarray) -> list[Any]:
    """world -> {arm}_tcp (measured pose) and world -> {arm}_tcp_desired (position only) for one row."""
    identity = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    out = []
    for a, arm in enumerate(ARMS):
        for child, pos, rot in (
            (f"{arm}_tcp", tcp[a], _quat_xyzw(quat[a])),
            (f"{arm}_tcp_desired", tcp_d[a], identity),
        ):
            out.append(
                {
                    "timestamp": stamp,
                    "parent_frame_id": "world",
                    "child_frame_id": child,
                    "translation": _xyz(pos),
                    "rotation": rot,
                }
            )
    return out


def _force_arrows(tcp: np.ndarray, forces: dict[str, np.ndarray]) -> list[Any]:
    """Foxglove arrows for one row's forces (kind -> arms x 3) at the TCPs; none for a zero force."""
    arrows = []
    for kind, rgba in MARKER_RGBA.items():
        for a in range(len(ARMS)):
            f = forces[kind][a]
            n = float(np.linalg.norm(f))
            if n < MARKER_HIDE_BELOW_N:
                continue
            length = MARKER_M_PER_N * n
            arrows.append(
                {
                    "pose": {"position": _xyz(tcp[a]), "orientation": _quat_xyzw(arrow_orientation(f))},
                    "shaft_length": 0.8 * length,
                    "shaft_diameter": 0.01,
                    "head_length": 0.2 * length,
                    "head_diameter": 0.025,
                    "color": dict(zip("rgba", rgba, strict=True)),
                }
            )
    return arrows


def _row_messages(table: RunTable) -> Iterator[tuple[int, dict[str, Any]]]:
    """(row, {topic: message}) for every row of the table."""
    joints = table.joint_names
    J = {k: table.joint_group(k) for k in ("q", "qd", "q_d", "qd_d", "tau_rec", "tau_biman", "tau_vft")}
    J |= {k: table.joint_group(k) for k in ("tau_ff", "tau_u", "tau_measured")}
    tcp, tcp_d = table.arm_vectors("tcp"), table.arm_vectors("tcp_d")
    quat = table.arm_vectors("tcp_quat", QUATERNION)
    forces = {k: table.arm_vectors(k) for k in ("applied_n", "estimated_n")}
    e_abs, e_rel = table.task("e_abs"), table.task("e_rel")
    dist, dist_d = table.col("hand_distance_m"), table.col("hand_distance_d_m")
    switches = table.cols([f"{n}_on" for n in SWITCH_NAMES]) > 0.5
    gains = table.cols(list(GAIN_NAMES))
    translation, episode = table.col("vft_translation"), table.col("episode")
    safety, playing = table.col("safety_stop") > 0.5, table.col("playing") > 0.5
    start, t_s = table.start_ns(), table.col("t_s")
    for i in range(table.rows):
        ns = start + round(float(t_s[i]) * 1e9)
        stamp = _time(ns)

        def joint_state(pos: str, vel: str, eff: str, frame: str, i: int = i, stamp: Any = stamp) -> dict[str, Any]:
            return {
                "header": {"stamp": stamp, "frame_id": frame},
                "name": joints,
                "position": J[pos][i].tolist(),
                "velocity": J[vel][i].tolist(),
                "effort": J[eff][i].tolist(),
            }

        transforms = _tcp_transforms(stamp, tcp[i], quat[i], tcp_d[i])
        arrows = _force_arrows(tcp[i], {kind: f[i] for kind, f in forces.items()})
        msgs: dict[str, Any] = {
            "/joint_states": joint_state("q", "qd", "tau_measured", "measured"),
            "/joint_states/desired": joint_state("q_d", "qd_d", "tau_u", "desired"),
            "/torques": {"name": joints}
            | {k: J[k][i].tolist() for k in ("tau_rec", "tau_biman", "tau_vft", "tau_ff", "tau_u", "tau_measured")},
            "/tf": {"transforms": transforms},
            "/forces/markers": {
                "deletions": [],
                "entities": [
                    {
                        "timestamp": stamp,
                        "frame_id": "world",
                        "id": "forces",
                        "lifetime": {"sec": 0, "nsec": 0},
                        "frame_locked": False,
                        "arrows": arrows,
                    }
                ],
            },
            "/errors": {
                "e_abs": e_abs[i].tolist(),
                "e_rel": e_rel[i].tolist(),
                "e_abs_m": float(np.linalg.norm(e_abs[i, :3])),
                "e_rel_m": float(np.linalg.norm(e_rel[i, :3])),
                "hand_distance_m": float(dist[i]),
                "hand_distance_d_m": float(dist_d[i]),
            },
            "/controller": {
                "switches": dict(zip(SWITCH_NAMES, (bool(s) for s in switches[i]), strict=True)),
                "variant": variant_of(Switches(*(bool(s) for s in switches[i]))),
                "vft_translation": _translation(float(translation[i])),
                "gains": dict(zip(GAIN_NAMES, (float(g) for g in gains[i]), strict=True)),
                "episode": int(episode[i]),
                "safety_stop": bool(safety[i]),
                "playing": bool(playing[i]),
            },
        }
        for kind in ("applied", "estimated"):
            for a, arm in enumerate(ARMS):
                msgs[f"/forces/{kind}/{arm}"] = _xyz(forces[f"{kind}_n"][i, a])
        yield i, msgs


def write_mcap(table: RunTable, out: IO[bytes]) -> dict[str, int]:
    """Write the run as MCAP (JSON messages, schemas as in the module docstring) to a binary stream.

    Returns:
        topic -> number of messages written.
    """
    from mcap.writer import CompressionType, Writer

    if not np.all(np.isfinite(table.values)):
        raise InputError(f"the run {table.run_id} holds non-finite values; MCAP's JSON messages cannot carry them")
    writer = Writer(out, compression=CompressionType.LZ4)  # lz4 comes with mcap; zstd would need zstandard
    writer.start(profile="", library=f"bimanual-cmp {__version__}")
    schema_ids = {
        name: writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        for name, schema in SCHEMAS.items()
    }
    channels = {
        topic: writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_ids[schema])
        for topic, schema in mcap_channels(table).items()
    }
    counts = dict.fromkeys(channels, 0)
    start, t_s = table.start_ns(), table.col("t_s")

    def add(topic: str, ns: int, message: dict[str, Any]) -> None:
        data = json.dumps(message, allow_nan=False, separators=(",", ":")).encode()
        writer.add_message(channels[topic], log_time=ns, data=data, publish_time=ns, sequence=counts[topic])
        counts[topic] += 1

    for i, msgs in _row_messages(table):
        ns = start + round(float(t_s[i]) * 1e9)
        for topic, message in msgs.items():
            add(topic, ns, message)
    for event in run_events(table):
        ns = start + round(event.t_s * 1e9)
        add(
            "/events",
            ns,
            {
                "timestamp": _time(ns),
                "level": event.level,
                "message": event.message,
                "name": event.kind,
                "file": table.run_id,
                "line": 0,
            },
        )
    writer.finish()
    return counts


def mcap_bytes(table: RunTable) -> bytes:
    """The MCAP file of a run, in memory."""
    buffer = io.BytesIO()
    write_mcap(table, buffer)
    return buffer.getvalue()


# -- figure ----------------------------------------------------------------------------------------
def _shade(ax: Any, t: np.ndarray, on: np.ndarray, colour: str, label: str) -> None:
    """Shade the intervals where a flag is set (one legend entry)."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], on.astype(int), [0]))))
    for k, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(t[a], t[b - 1], color=colour, alpha=0.12, lw=0, label=label if k == 0 else None)


def run_figure(table: RunTable, dpi: int = 110) -> Figure:
    """A figure of the run like the paper's Figs. 4-8: task errors, forces and torque terms over time.

    Panels (time in s): |e_abs| and |e_rel| position errors [mm]; the hands' distance error [mm];
    applied and estimated force magnitudes per arm [N]; the torque terms' magnitudes per arm
    (2-norm over the arm's joints) [N m]. Drags and scripted pushes are shaded, resets marked.

    Raises:
        InputError: the run has no rows.
    """
    if table.rows == 0:
        raise InputError(f"the run {table.run_id} has no rows to draw")
    from matplotlib.figure import Figure  # the object API: no pyplot state, safe in server threads

    t = table.col("t_s")
    fig = Figure(figsize=(9.0, 9.5), dpi=dpi, layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    pushed = np.zeros(table.rows, dtype=bool)
    for arm in ARMS:
        pushed |= (table.col(f"push_on[{arm}]") > 0.5) | (table.col(f"drag_on[{arm}]") > 0.5)
    resets = [e.t_s for e in run_events(table) if e.kind == "reset"]

    ax = axes[0]
    ax.plot(t, 1e3 * np.linalg.norm(table.task("e_abs")[:, :3], axis=1), label="|e_abs| (absolute task)")
    ax.plot(t, 1e3 * np.linalg.norm(table.task("e_rel")[:, :3], axis=1), label="|e_rel| (relative task)")
    ax.set_ylabel("position error [mm]")

    ax = axes[1]
    distance_error_mm = 1e3 * (table.col("hand_distance_m") - table.col("hand_distance_d_m"))
    ax.plot(t, distance_error_mm, color="C2", label="measured - desired")
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set_ylabel("hands' distance\nerror [mm]")

    ax = axes[2]
    for a, arm in enumerate(ARMS):
        for kind, style in (("applied_n", "-"), ("estimated_n", "--")):
            magnitude = np.linalg.norm(table.arm_vectors(kind)[:, a], axis=1)
            ax.plot(t, magnitude, style, color=f"C{a}", label=f"{arm}: {kind.split('_')[0]}")
    ax.set_ylabel("force [N]")

    ax = axes[3]
    joint_arms = np.array([j.split("/")[0] for j in table.joint_names])
    for k, term in enumerate(("tau_rec", "tau_biman", "tau_vft")):
        values = table.joint_group(term)
        for a, arm in enumerate(ARMS):
            norm = np.linalg.norm(values[:, joint_arms == arm], axis=1)
            ax.plot(t, norm, ("-", "--")[a], color=f"C{k + 3}", label=f"|{term}| {arm}")
    ax.set_ylabel("torque term [N m]")
    ax.set_xlabel("time since the recording started [s]")

    for ax in axes:
        _shade(ax, t, pushed, "C3", "push or drag")
        for k, tr in enumerate(resets):
            ax.axvline(tr, color="0.3", lw=0.8, ls=":", label="reset" if k == 0 else None)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=3)
    seen: list[str] = []
    for row in table.cols([f"{n}_on" for n in SWITCH_NAMES]) > 0.5:
        name = variant_of(Switches(*(bool(s) for s in row))) or "custom"
        if not seen or seen[-1] != name:
            seen.append(name)
    note = f" · {table.meta['note']}" if table.meta.get("note") else ""
    fig.suptitle(f"{table.run_id} · variant {' -> '.join(seen)}{note}", fontsize=10)
    return fig


def figure_png(table: RunTable) -> bytes:
    """The figure of the run (run_figure) as PNG bytes."""
    buffer = io.BytesIO()
    run_figure(table).savefig(buffer, format="png")
    return buffer.getvalue()
