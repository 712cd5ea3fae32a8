"""The MCAP file as Foxglove reads it: the official schemas, the robot, a frame per link, joint states.

One in-process live session records a short run with a scripted push and a switch change. The file
is read back with the ``mcap`` reader; Foxglove-typed messages are decoded with protobuf from the
schema the file carries, which must be byte for byte the one of the official ``foxglove-sdk``.
"""

from __future__ import annotations

import io
import json
import time
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np
import pytest
from inprocess import tick_until_answered
from serving import HANG_S

from app.control import VARIANTS
from app.robot import ARMS, Robot
from app.server.export import RunTable, mcap_bytes, mcap_channels, run_events
from app.server.mcap_export import FOXGLOVE_TYPES, JSON_SCHEMAS, MARKER_HIDE_BELOW_N, URDF_TOPIC, relative_pose
from app.server.protocol import ScriptedPush, SetSwitches, StartRecording, StopRecording
from app.server.runlog import RunStore
from app.server.session import LiveSession
from app.sim import PushProfile

DECIMATION = 5
PUSH_PEAK_N = 20.0


@pytest.fixture(scope="module")
def table(robot: Robot, short_cmp: Any, tmp_path_factory: pytest.TempPathFactory) -> RunTable:
    store = RunStore(tmp_path_factory.mktemp("runs"))
    session = LiveSession(robot, short_cmp[0], store)
    session.submit(SetSwitches(VARIANTS["rec"]))
    # the run starts when the loop answers (its files open off the loop thread; a loaded machine takes longer)
    tick_until_answered(session, session.submit(StartRecording(DECIMATION, "foxglove test")))
    for _ in range(150):
        session.tick()
    session.submit(SetSwitches(VARIANTS["entire"]))
    session.submit(ScriptedPush(PushProfile("right", (0.0, 1.0, 0.0), PUSH_PEAK_N, 0.05, 0.3)))
    for _ in range(450):
        session.tick()
    run_id = session.snapshot().recording
    assert run_id is not None
    session.submit(StopRecording(run_id))
    session.tick()
    deadline = time.monotonic() + HANG_S
    while not store.meta(run_id).get("stopped_utc"):
        assert time.monotonic() < deadline, "the run log was not completed"
        time.sleep(0.01)
    return RunTable.from_csv(store.complete_csv_bytes(run_id), store.meta(run_id))


def _decoder(schema_name: str, fds_bytes: bytes) -> Any:
    """A protobuf message class for a schema name, built from the FileDescriptorSet in the file."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(fds_bytes)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


@pytest.fixture(scope="module")
def read_back(table: RunTable) -> dict[str, Any]:
    """The file read back: summary, attachments, metadata and every message decoded, by topic."""
    from mcap.reader import make_reader

    data = mcap_bytes(table)
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    decoders: dict[int, Any] = {}
    for sid, schema in summary.schemas.items():
        if schema.encoding == "protobuf":
            decoders[sid] = _decoder(schema.name, schema.data)
    by_topic: dict[str, list[tuple[int, Any]]] = {}
    for schema, channel, message in make_reader(io.BytesIO(data)).iter_messages(log_time_order=True):
        assert schema is not None
        if channel.message_encoding == "protobuf":
            decoded = decoders[schema.id].FromString(message.data)
        else:
            decoded = json.loads(message.data)
        by_topic.setdefault(channel.topic, []).append((message.log_time, decoded))
    attachments = list(make_reader(io.BytesIO(data)).iter_attachments())
    metadata = list(make_reader(io.BytesIO(data)).iter_metadata())
    return {"summary": summary, "by_topic": by_topic, "attachments": attachments, "metadata": metadata}


def test_foxglove_schemas_are_the_official_ones(read_back: dict[str, Any], table: RunTable) -> None:
    import foxglove.messages as fg

    summary = read_back["summary"]
    topics = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    assert {t: s.name for t, s in topics.items()} == mcap_channels(table)
    for topic, schema in topics.items():
        if schema.name.startswith("foxglove."):
            official = getattr(fg, schema.name.removeprefix("foxglove.")).get_schema()
            assert schema.encoding == official.encoding == "protobuf", topic
            assert schema.data == bytes(official.data), f"{topic}: not the foxglove-sdk schema of {schema.name}"
            assert (
                summary.channels[next(c for c, ch in summary.channels.items() if ch.topic == topic)].message_encoding
                == "protobuf"
            )
        else:
            assert schema.name in JSON_SCHEMAS and schema.encoding == "jsonschema", topic
    assert set(FOXGLOVE_TYPES) <= {s.name for s in topics.values()}
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    once = {URDF_TOPIC, "/robot"}
    assert counts == {t: 1 if t in once else len(run_events(table)) if t == "/events" else table.rows for t in topics}


def test_joint_states_use_foxglove_field_names_and_the_logged_values(
    read_back: dict[str, Any], table: RunTable
) -> None:
    states = read_back["by_topic"]["/joint_states"]
    desired = read_back["by_topic"]["/joint_states/desired"]
    q, qd, tau = table.joint_group("q"), table.joint_group("qd"), table.joint_group("tau_measured")
    times = np.array([t for t, _ in states])
    assert times[0] == table.start_ns() + round(table.col("t_s")[0] * 1e9)
    assert np.allclose(np.diff(times), DECIMATION * 1e6, atol=2e3)  # ns
    for i in (0, table.rows // 2, table.rows - 1):
        msg = states[i][1]
        assert msg.timestamp.seconds * 10**9 + msg.timestamp.nanos == times[i]
        assert [j.name for j in msg.joints] == table.joint_names
        assert [j.position for j in msg.joints] == pytest.approx(q[i].tolist())
        assert [j.velocity for j in msg.joints] == pytest.approx(qd[i].tolist())
        assert [j.effort for j in msg.joints] == pytest.approx(tau[i].tolist())
        assert [j.position for j in desired[i][1].joints] == pytest.approx(table.joint_group("q_d")[i].tolist())


def _chain(tf: Any, frame: str) -> tuple[np.ndarray, np.ndarray]:
    """A frame's world pose, composed along the parents in one FrameTransforms message."""
    by_child = {t.child_frame_id: t for t in tf.transforms}
    p, q = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    while frame in by_child:
        t = by_child[frame]
        tr = np.array([t.translation.x, t.translation.y, t.translation.z])
        rq = np.array([t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z])
        # world <- parent <- ... : apply this transform before the ones found so far
        p = tr + _rotate(rq, p)
        q = _mul(rq, q)
        frame = t.parent_frame_id
    assert frame == "world"
    return p, q


def _mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, v1, w2, v2 = a[0], a[1:], b[0], b[1:]
    return np.concatenate(([w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)))


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    return _mul(_mul(q, np.concatenate(([0.0], v))), q * np.array([1, -1, -1, -1]))[1:]


def test_a_frame_per_link_agrees_with_pinocchio_on_the_urdf(read_back: dict[str, Any], table: RunTable) -> None:
    """The URDF in the file, read by pinocchio (another engine), puts every link where /tf does."""
    import pinocchio as pin

    (urdf_msg,) = read_back["by_topic"][URDF_TOPIC]
    urdf = urdf_msg[1]["data"]
    (attachment,) = read_back["attachments"]
    assert attachment.name == "robot.urdf" and attachment.data.decode() == urdf
    (meta,) = read_back["metadata"]
    assert meta.metadata["urdf_topic"] == URDF_TOPIC and meta.metadata["run_id"] == table.run_id
    links = {link.get("name") for link in ET.fromstring(urdf).iter("link")}
    model = pin.buildModelFromXML(urdf)
    data = model.createData()
    assert set(model.names[1:]) == set(table.joint_names)
    q_logged = table.joint_group("q")
    for i in (0, table.rows - 1):
        _, tf = read_back["by_topic"]["/tf"][i]
        body_frames = {t.child_frame_id for t in tf.transforms} - {
            f"{a}_tcp{s}" for a in ARMS for s in ("", "_desired")
        }
        assert body_frames <= links and len(body_frames) == len(links) - 1  # all but the root, world
        q = np.array([q_logged[i, table.joint_names.index(n)] for n in model.names[1:]])
        pin.framesForwardKinematics(model, data, q)
        for arm in ARMS:
            link = f"{arm}/link7"
            placement = data.oMf[model.getFrameId(link)]
            p, quat = _chain(tf, link)
            assert p == pytest.approx(placement.translation, abs=1e-9)
            R = pin.Quaternion(quat[0], quat[1], quat[2], quat[3]).toRotationMatrix()
            assert np.allclose(R, placement.rotation, atol=1e-9)
        # the measured TCP frame is the logged pose
        tcp = {t.child_frame_id: t for t in tf.transforms}[f"{ARMS[0]}_tcp"]
        logged = table.arm_vectors("tcp")[i, 0]
        assert [tcp.translation.x, tcp.translation.y, tcp.translation.z] == pytest.approx(logged.tolist())


def test_desired_frames_carry_their_rotation(read_back: dict[str, Any], table: RunTable) -> None:
    """world -> {arm}_tcp_desired is the TCP at q_d: its position is the logged tcp_d, its rotation
    not the identity, and while the arms track it stays near the measured TCP's rotation."""
    tcp_d = table.arm_vectors("tcp_d")
    for i in (0, table.rows // 2):
        _, tf = read_back["by_topic"]["/tf"][i]
        frames = {t.child_frame_id: t for t in tf.transforms}
        for a, arm in enumerate(ARMS):
            d, m = frames[f"{arm}_tcp_desired"], frames[f"{arm}_tcp"]
            assert [d.translation.x, d.translation.y, d.translation.z] == pytest.approx(tcp_d[i, a].tolist(), abs=2e-3)
            qd = np.array([d.rotation.w, d.rotation.x, d.rotation.y, d.rotation.z])
            qm = np.array([m.rotation.w, m.rotation.x, m.rotation.y, m.rotation.z])
            assert abs(qd[0]) < 0.999  # not the identity: the hands point down at the table
            assert abs(float(qd @ qm)) > np.cos(0.05)  # within 0.1 rad of the measured TCP


def test_the_robot_is_drawn_in_its_link_frames(read_back: dict[str, Any]) -> None:
    ((_, scene),) = read_back["by_topic"]["/robot"]
    _, tf = read_back["by_topic"]["/tf"][0]
    frames = {t.child_frame_id for t in tf.transforms} | {"world"}
    ids = {e.frame_id for e in scene.entities}
    assert {f"{a}/link{k}" for a in ARMS for k in range(1, 8)} <= ids <= frames
    for entity in scene.entities:
        assert entity.frame_locked, entity.id
        for tri in entity.triangles:
            assert len(tri.indices) % 3 == 0 and len(tri.indices) > 0
            assert max(tri.indices) < len(tri.points)
            assert tri.color.a > 0


def test_force_arrows_and_events(read_back: dict[str, Any], table: RunTable) -> None:
    by_topic = read_back["by_topic"]
    push_y = [m.y for _, m in by_topic["/forces/applied/right"]]
    assert max(push_y) == pytest.approx(PUSH_PEAK_N, rel=0.01)
    applied = np.linalg.norm(table.arm_vectors("applied_n"), axis=2)
    drawn = [sum(1 for a in m.entities[0].arrows if a.color.r > 0.5) for _, m in by_topic["/forces/markers"]]
    assert drawn == [int((applied[i] >= MARKER_HIDE_BELOW_N).sum()) for i in range(table.rows)]
    assert [m.message for _, m in by_topic["/events"]] == [e.message for e in run_events(table)]
    assert by_topic["/controller"][-1][1]["variant"] == "entire"


def test_relative_pose_inverts_composition() -> None:
    rng = np.random.default_rng(3)
    qa, qb = rng.normal(size=4), rng.normal(size=4)
    qa, qb = qa / np.linalg.norm(qa), qb / np.linalg.norm(qb)
    pa, pb = rng.normal(size=3), rng.normal(size=3)
    p, q = relative_pose(pa, qa, pb, qb)
    assert pa + _rotate(qa, p) == pytest.approx(pb, abs=1e-12)
    assert abs(float(_mul(qa, q) @ qb)) == pytest.approx(1.0, abs=1e-12)
