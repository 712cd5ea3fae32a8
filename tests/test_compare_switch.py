"""Switching compare mode while the demo runs: POST /api/control {"action": "compare"}, the scene's
rebuild of the other rigs' nodes, and the page's compare control in a browser.

The API tests run ``python -m app serve`` on a copy of the learned data (the switch replaces the session
inside its supervised loop process); the scene tests drive a SceneServer whose session's rigs change
under it, and its panel's "Apply compare" against a real loop process.
"""

from __future__ import annotations

import math
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from serving import CHROMIUM, UI_HANG_MS, Served, chromium, ready_server, wait_ticks, wait_until

from app.bench.server import free_port
from app.cmp import CMP
from app.cmp.store import cmp_filename
from app.control import VARIANTS, Reference, reference_from_cmp
from app.robot import Robot
from app.server.api import create_app
from app.server.api.schemas import StateResponse
from app.server.app import STATIC_DIR
from app.server.compare import MAX_RIGS, parse_compare
from app.server.remote import SessionProcess
from app.server.runlog import RunStore
from app.server.scene import SceneServer
from app.server.scene.gui import LABELS
from app.server.scene.meshes import POSE_DEADBAND_M
from app.server.scene.rigs import framing_points
from app.server.scene.server import framing_camera, home_points
from app.server.session import LiveSession
from app.server.state import ServerState

RIGS = ("rec", "biman", "entire")
#: A push of the paper's size on the left arm, long enough to be seen in several snapshots.
PUSH = {"arm": "left", "direction": [0.0, 1.0, 0.0], "peak_n": 20.0, "start_s": 0.0, "duration_s": 3.0}


def state_of(served: Served) -> dict[str, Any]:
    r = served.client.get("/api/state")
    assert r.status_code == 200, r.text
    return dict(r.json())


def switch(served: Served, compare: str) -> tuple[dict[str, Any], float]:
    """POST the switch; its answer and the wall time from the request to the answer [s] (the answer
    comes once the new rigs' loop ticks)."""
    t0 = time.monotonic()
    r = served.client.post("/api/control", json={"action": "compare", "compare": compare})
    elapsed = time.monotonic() - t0
    assert r.status_code == 200, r.text
    return dict(r.json()), elapsed


@pytest.fixture(scope="module")
def module_server(learned_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """One server for this module's API and page tests (they switch its mode; none breaks it)."""
    tmp = tmp_path_factory.mktemp("compare-switch")
    data = Path(shutil.copytree(learned_data, tmp / "data"))
    with ready_server(data, tmp / "server.log", poll_s=0.2) as s:
        yield s


@pytest.fixture()
def served(module_server: Served) -> Served:
    """The module's server with one rig at the start of a test (whatever mode the last test left)."""
    if state_of(module_server)["rigs"]:
        switch(module_server, "")
    return module_server


def last_event_seq(served: Served) -> int:
    return int(served.client.get("/api/events").json()["last_seq"])


def compare_events_after(served: Served, seq: int) -> int:
    events = served.client.get("/api/events", params={"after": seq}).json()["events"]
    return sum(e["kind"] == "compare" for e in events)


@pytest.mark.slow
def test_compare_mode_is_switched_on_and_off_through_the_api(served: Served) -> None:
    before = state_of(served)
    assert before["rigs"] == []
    seq, restarts = last_event_seq(served), served.client.get("/api/health").json()["loop_restarts"]
    # settings a user made, which the switch carries over (202: queued by a loop a loaded machine stalls)
    for path, body in (
        ("/api/gains", {"K_abs_pos_n_per_m": 150.0}),
        ("/api/switches", {"vft_translation": "displacement"}),
        ("/api/load", {"arm": "left", "kg": 1.5}),
    ):
        r = served.client.post(path, json=body)
        assert r.status_code in (200, 202), (path, r.text)

    def applied() -> bool:
        s = state_of(served)
        return (
            s["gains"]["K_abs_pos_n_per_m"] == 150.0
            and s["vft_translation"] == "displacement"
            and (s["load_kg"]["left"] == 1.5)
        )

    wait_until(applied, "the settings were not applied")
    started: list[str] = []

    def recording() -> bool:  # a 503: the loop did not acknowledge the start in time (rolled back): again
        r = served.client.post("/api/runs/start", json={"note": "before the switch", "decimation": 10})
        assert r.status_code in (200, 503), r.text
        started[:] = [r.json()["run_id"]] if r.status_code == 200 else []
        return bool(started)

    wait_until(recording, "no recording started", poll_s=0.5)
    run_id = started[0]
    wait_ticks(served.tick, 200)  # rows in the log

    answer, switch_on_s = switch(served, ",".join(RIGS))
    assert [r["name"] for r in answer["rigs"]] == list(RIGS) and answer["stopped_recording"] == run_id
    print(f"\nswitch to {len(RIGS)} rigs: {switch_on_s:.2f} s from the request to the new rigs ticking")
    state = state_of(served)
    assert [(r["name"], r["variant"]) for r in state["rigs"]] == [(v, v) for v in RIGS]
    assert state["variant"] == RIGS[0]  # the main rig runs the list's first variant
    assert state["gains"]["K_abs_pos_n_per_m"] == 150.0 and state["vft_translation"] == "displacement"
    assert state["load_kg"]["left"] == 1.5 and state["recording"] is None
    wait_ticks(served.tick, 100)  # the new rigs tick
    # the recording was stopped cleanly: a complete, readable log of the one-rig run
    meta = served.client.get(f"/api/runs/{run_id}").json()
    assert meta["status"] == "stopped" and "compare mode" in meta["ended"], meta
    csv = served.client.get(f"/api/runs/{run_id}/csv")
    assert csv.status_code == 200 and csv.text.count("\n") - 1 == meta["rows"] > 0

    # a scripted push reaches every rig
    assert served.client.post("/api/push", json=PUSH).status_code in (200, 202)

    def every_rig_pushed() -> bool:
        forces = [np.linalg.norm(r["applied_n"]["left"]) for r in state_of(served)["rigs"]]
        return len(forces) == len(RIGS) and min(forces) > 1.0

    wait_until(every_rig_pushed, "the push did not show on every rig at once")

    answer, switch_off_s = switch(served, "")
    assert answer["rigs"] == []
    print(f"switch back to one rig: {switch_off_s:.2f} s")
    wait_ticks(served.tick, 100)
    state = state_of(served)
    StateResponse.model_validate(state)  # the top-level contract of one rig
    assert state["rigs"] == [] and state["variant"] == RIGS[0]  # the main rig's switches stay
    assert state["gains"]["K_abs_pos_n_per_m"] == 150.0 and math.isfinite(state["e_abs_m"])
    assert served.client.get("/api/history").json()["rigs"] == []
    health = served.client.get("/api/health").json()
    assert health["ready"] and health["loop_restarts"] == restarts  # a switch is no death of the loop
    assert compare_events_after(served, seq) == 2


def test_a_bad_compare_list_is_refused_with_its_reason_and_nothing_changes(served: Served) -> None:
    refused = {
        "rec,bimanual": (400, "bimanual"),  # not a variant: the variants are listed
        ",".join(["rec"] * (MAX_RIGS + 1)): (400, f"at most {MAX_RIGS}"),
        "nan": (400, "entire"),
        "rec,,entire": (400, "comma-separated"),
    }
    pid_before = served.client.get("/api/health").json()
    seq = last_event_seq(served)
    for text, (status, reason) in refused.items():
        r = served.client.post("/api/control", json={"action": "compare", "compare": text})
        assert r.status_code == status and reason in r.json()["detail"], (text, r.text)
    junk: list[Any] = [
        {"action": "compare"},  # no list
        {"action": "pause", "compare": "rec"},  # a list with another action
        {"action": "compare", "compare": 3.0},
        {"action": "compare", "compare": ["rec", "biman"]},
        {"action": "compare", "compare": "rec," * 100},  # beyond the field's length
    ]
    for body in junk:
        r = served.client.post("/api/control", json=body)
        assert r.status_code == 422, (body, r.text)
    nan = served.client.post(
        "/api/control", content=b'{"action": "compare", "compare": NaN}', headers={"Content-Type": "application/json"}
    )
    assert nan.status_code == 422, nan.text
    tick = wait_ticks(served.tick, 50)  # the same loop goes on ticking
    state = state_of(served)
    assert state["rigs"] == [] and state["tick"] >= tick
    health = served.client.get("/api/health").json()
    assert health["ready"] and health["loop_restarts"] == pid_before["loop_restarts"]
    assert compare_events_after(served, seq) == 0


def test_an_in_process_loop_refuses_a_switch_with_409_after_checking_the_list(  # type: ignore[no-untyped-def]
    robot: Robot, short_cmp, short_reference, tmp_path: Path
) -> None:
    live = LiveSession(robot, short_cmp[0], RunStore(tmp_path / "runs"), reference=short_reference)
    live.start()
    try:
        state = ServerState(data_dir=tmp_path, runs=live.runs, session=live, status="running")
        with TestClient(create_app(state, STATIC_DIR)) as api:
            wait_until(lambda: api.get("/api/health").json()["ready"], "the in-process loop is not ready")
            bad = api.post("/api/control", json={"action": "compare", "compare": "rec,nope"})
            assert bad.status_code == 400 and "nope" in bad.json()["detail"]
            r = api.post("/api/control", json={"action": "compare", "compare": "rec,biman"})
            assert r.status_code == 409 and "in-process" in r.json()["detail"], r.text
            assert api.get("/api/state").json()["rigs"] == []
    finally:
        live.stop()


# -- the scene ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def reference(robot: Robot, learned_cmp: CMP) -> Reference:
    return reference_from_cmp(robot, learned_cmp)


def started_session(robot: Robot, cmp: CMP, reference: Reference, folder: Path, compare: str) -> LiveSession:
    """A warmed-up session (its snapshot has its rigs), ticked by hand: no loop thread."""
    session = LiveSession(
        robot, cmp, RunStore(folder), reference=reference, compare=parse_compare(compare) if compare else ()
    )
    session.warm_up()
    for _ in range(20):
        session.tick()
    return session


def rebuilt_for(scene: SceneServer, state: ServerState, session: LiveSession, compare: str) -> int:
    """Hand the scene a session with other rigs; check its rebuild; returns how many followers it draws."""
    old, main_frames = scene.rig_nodes, dict(scene.nodes.body_frames)
    names = tuple(r.name for r in session.snapshot().rigs) if compare else ()
    state.session = session
    position, look_at = framing_camera(framing_points(home_points(), max(len(names), 1)))

    def rebuilt() -> bool:  # the nodes and then the camera (one rig's empty nodes also stand while rebuilding)
        camera = scene.server.initial_camera
        framed = np.allclose(camera.position, position) and np.allclose(camera.look_at, look_at)
        return scene.rig_nodes.built_for == names and framed

    wait_until(rebuilt, f"the scene did not rebuild and reframe for {compare!r}")
    nodes = scene.rig_nodes
    assert [root.name for root in nodes.roots] == [f"/rigs/{n}" for n in names[1:]]
    assert len(nodes.labels) == len(names)  # the main rig's label and one per follower (none for one rig)
    assert (nodes.folder is not None) == bool(names)  # the compare panel only in compare mode
    removed = [*old.roots, *old.labels, *(m for ms in old.meshes for m in ms)]
    assert all(h._impl.removed for h in removed)  # every old node went (viser's own flag)
    assert old.folder is None or old.folder._impl.removed
    np.testing.assert_allclose(scene.server.initial_camera.position, position)
    np.testing.assert_allclose(scene.server.initial_camera.look_at, look_at)
    assert scene.nodes.body_frames == main_frames  # the main rig's nodes (and its handles) stay
    if names:  # the new followers follow their rigs' snapshots
        for _ in range(50):
            session.tick()
        snap = session.snapshot()
        body, frame = next(iter(nodes.frames[-1].items()))
        wait_until(
            lambda: np.abs(frame.position - snap.rigs[-1].body_pos[body]).max() <= POSE_DEADBAND_M,
            "the last rig's nodes do not follow its snapshot",
        )
    return len(nodes.roots)


@pytest.mark.slow
def test_the_scene_rebuilds_the_other_rigs_when_their_count_changes(
    robot: Robot, learned_cmp: CMP, reference: Reference, tmp_path: Path
) -> None:
    """The update thread follows the session's rigs: 1 -> 3 -> 2 -> 1, old nodes removed, camera reframed.

    (The session object is swapped here; in serve it stays one SessionProcess whose snapshot's rigs change.)
    """
    one = started_session(robot, learned_cmp, reference, tmp_path / "one", "")
    state = ServerState(data_dir=tmp_path, runs=one.runs, session=one, status="running")
    scene = SceneServer(state, "127.0.0.1", free_port())
    try:
        scene.start()
        assert scene.wait_built(60.0) and scene.rig_nodes.roots == []
        followers = [
            rebuilt_for(scene, state, started_session(robot, learned_cmp, reference, tmp_path / f"s{i}", c), c)
            for i, c in enumerate(("rec,biman,entire", "entire,none", ""))
        ]
        assert followers == [2, 1, 0]
    finally:
        scene.stop()


@pytest.mark.slow
def test_the_scene_panel_switches_compare_mode_and_the_scene_follows(  # type: ignore[no-untyped-def]
    robot: Robot, short_cmp, tmp_path: Path
) -> None:
    """The panel's "Apply compare" takes the API's path (its refusals and its answer in "Last command"),
    and the scene of a real supervised loop process rebuilds its rigs."""
    path = tmp_path / cmp_filename(2.5, False)
    short_cmp[0].save(path)
    proc = SessionProcess(robot, path, RunStore(tmp_path / "runs"))
    proc.start()
    state = ServerState(data_dir=tmp_path, runs=proc.runs, session=proc, status="running")
    scene = SceneServer(state, "127.0.0.1", free_port())
    try:
        scene.start()
        assert scene.wait_built(60.0)
        gui = scene.gui

        def clicked(text: str | None) -> str:
            if text is not None:
                gui.gui_compare.value = text
            worker = gui.on_compare_clicked()
            assert worker is not None
            worker.join()
            return str(gui.gui_ack.content)

        refused = clicked("rec,nope")
        assert f"{LABELS['compare']}: refused" in refused and "nope" in refused
        assert clicked("rec,biman").endswith("done: the loop now runs 2 rigs (rec, biman)")
        wait_until(lambda: scene.rig_nodes.built_for == ("rec", "biman"), "the scene did not show the new rigs")
        wait_until(lambda: gui.gui_compare.value == "rec,biman", "the panel does not show the rigs running")
        worker = gui.on_compare_clicked("")  # "One rig"
        assert worker is not None
        worker.join()
        assert f"{LABELS['compare_off']}: done: the loop now runs one rig" in str(gui.gui_ack.content)
        wait_until(lambda: scene.rig_nodes.built_for == () and not scene.rig_nodes.roots, "the rigs did not go")
        assert proc.health().ready and proc.restart_count == 0
    finally:
        scene.stop()
        proc.stop()


# -- the page -------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} is missing")
def test_the_page_switches_to_compare_mode_and_shows_its_panel(served: Served) -> None:
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    from playwright.sync_api import expect

    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1400, "height": 1200})
        page.goto(f"{served.base}/?scene=0")  # no 3D scene: the page's own control and panel
        variants = page.locator("#compare-variants button")
        expect(variants).to_have_count(len(VARIANTS))  # the schema's variants, as chips
        apply = page.locator("#btn-compare")
        expect(apply).to_have_text(LABELS["compare"])
        expect(page.locator("#btn-compare-off")).to_have_text(LABELS["compare_off"])
        expect(apply).to_be_enabled()
        page.locator("#compare-list").fill("rec,nope")
        apply.click()
        expect(page.locator("#compare-state")).to_contain_text("refused")
        expect(page.locator("#compare-state")).to_contain_text("nope")
        page.locator("#compare-list").fill("")
        for v in ("biman", "entire"):
            page.locator(f"#compare-variants button[data-variant={v}]").click()
        expect(page.locator("#compare-list")).to_have_value("biman,entire")
        apply.click()
        expect(page.locator("#compare")).to_be_visible(timeout=UI_HANG_MS)  # the compare plots and Table I
        expect(page.locator("#compare-table tbody tr")).to_have_count(2)
        expect(page.locator("#compare-state")).to_contain_text("running 2 rigs")
        assert [r["name"] for r in state_of(served)["rigs"]] == ["biman", "entire"]
        page.close()
