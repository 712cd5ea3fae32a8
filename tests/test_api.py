"""The HTTP API end to end: ``python -m app serve`` in a subprocess.

Most tests use the session's shared server (conftest.shared_server, on the learned data folder) and
leave it as they found it; the start-up from an empty folder (which learns the CMP) and Ctrl-C get a
server of their own. Waits are in the loop's own time (its tick counter), never wall-clock intervals.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import io
import itertools
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import types
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import msgspec
import numpy as np
import pytest
import websockets
from serving import (
    HANG_S,
    Served,
    api_tick,
    loop_ready_client,
    ready_request,
    ready_server,
    serve_command,
    set_playing,
    stop_server,
    wait_ticks,
    wait_until,
)

from app.bench.server import CAMERA_MESSAGE, SceneClient, decode_window, free_port
from app.cli import main as cli_main
from app.robot import Robot
from app.server.app import ServeOptions
from app.server.columns import log_columns
from app.server.scene.meshes import POSE_DEADBAND, POSE_DEADBAND_M

HANDLE_K_LABEL = "Handle k [N/m]"

REPO = Path(__file__).resolve().parent.parent
START_TIMEOUT_S = HANG_S
PEAK_N = 20.0
#: How far the published tick counter may trail the loop's [ticks]: it is published at 60 Hz (about 17
#: ticks apart at the real-time pace); this covers a late publication.
SNAPSHOT_SLACK_TICKS = 100


@dataclass
class Server:
    """A running ``serve`` subprocess and a client for it."""

    proc: subprocess.Popen[bytes]
    client: httpx.Client
    port: int
    viser_port: int
    data: Path
    log: Path
    startup: list[tuple[str, float, int, str]] = field(default_factory=list)  # status, progress, /api/state

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")


@pytest.fixture()
def learning_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A demo server with an empty data folder (so it learns its CMP), once it runs; its start-up seen."""
    tmp = tmp_path_factory.mktemp("serve")
    data, log = tmp / "data", tmp / "server.log"
    port, viser_port = free_port(), free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with log.open("wb") as out:
        proc = subprocess.Popen(serve_command(port, viser_port, data), cwd=REPO, stdout=out, stderr=out, env=env)
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0)
    srv = Server(proc, client, port, viser_port, data, log)
    deadline = time.monotonic() + START_TIMEOUT_S
    try:
        while True:
            assert proc.poll() is None, f"the server exited with {proc.returncode}:\n{srv.log_text()}"
            assert time.monotonic() < deadline, f"the server did not become ready:\n{srv.log_text()}"
            try:  # state first: once it answers 200 the session exists, so the health read after knows it
                st = client.get("/api/state")
                health = client.get("/api/health").json()
            except httpx.TransportError:
                time.sleep(0.1)
                continue
            srv.startup.append((health["status"], health["learning_progress"], st.status_code, st.text[:300]))
            if health["status"] == "running" and st.status_code == 200:
                break
            time.sleep(0.1)
        yield srv
    finally:
        client.close()
        stop_server(proc)


@pytest.fixture()
def server(shared_server: Served) -> Served:
    """The session's shared server (see conftest): leave it as you found it."""
    return shared_server


@pytest.fixture(scope="module")
def columns() -> list[str]:
    return log_columns(Robot().joint_names)


def wait_until_quiet(srv: Served | Server) -> None:
    """Wait until no push acts on the arms (the previous test's push has ended)."""
    wait_until(lambda: max(srv.client.get("/api/metrics").json()["applied_n"]) == 0.0, "a push still acts on the arms")


def push(srv: Served, **body: Any) -> dict[str, Any]:
    r = srv.client.post("/api/push", json=body)
    assert r.status_code == 200, r.text
    out: dict[str, Any] = r.json()
    assert out["applied"]
    return out


# -- start-up -------------------------------------------------------------------------------------
@pytest.mark.slow
def test_startup_reports_learning_then_runs(learning_server: Server) -> None:
    server = learning_server
    statuses = [s for s, _, _, _ in server.startup]
    assert statuses[-1] == "running"
    progress = [p for s, p, _, _ in server.startup if s == "learning"]
    assert progress, f"the learning phase was not seen: {server.startup}"
    assert progress == sorted(progress) and all(0.0 <= p <= 1.0 for p in progress)
    for status, _, code, text in server.startup:
        if status in ("starting", "learning"):
            assert code == 503, (status, code, text)
            assert "not ready" in json.loads(text)["detail"]
    log = server.log_text()
    assert f"http://127.0.0.1:{server.port}/" in log
    assert "learning the CMP" in log
    assert (server.data / "cmp_6dof_2.50kg.npz").is_file()


@pytest.mark.slow
def test_landing_page_docs_and_static(server: Server) -> None:
    c = server.client
    page = c.get("/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert "/static/app.js" in page.text
    for asset in ("/static/app.js", "/static/style.css"):
        assert c.get(asset).status_code == 200, asset
    assert c.get("/docs").status_code == 200
    spec = c.get("/openapi.json").json()
    expected = {"/api/health", "/api/state", "/api/switches", "/api/gains", "/api/control", "/api/push"} | {
        "/api/metrics",
        "/api/history",
        "/api/cmps",
        "/api/cmps/{name}",
        "/api/cmps/{name}/trajectory",
        "/api/runs",
        "/api/runs/start",
        "/api/runs/stop",
        "/api/runs/{run_id}",
        "/api/runs/{run_id}/csv",
    }
    assert expected <= set(spec["paths"])
    health = c.get("/api/health").json()
    assert health["ready"] and health["version"]


# -- control --------------------------------------------------------------------------------------
def test_switches_change_the_terms_on_the_next_tick(server: Server) -> None:
    c = server.client
    wait_until_quiet(server)
    r = c.post("/api/switches", json={"tau_vft": False})
    assert r.status_code == 200, r.text
    assert r.json() == {
        "switches": {"tau_rec": True, "tau_biman": True, "tau_vft": False, "tau_hold": False},
        "variant": "biman",
        "vft_translation": "force",
        "expected_torque": "posture",
        "applied": True,
        "queued": False,
    }
    try:
        push(server, arm="left", direction=[0, 1, 0], peak_n=PEAK_N, duration_s=1.5)

        # near the bump's middle, in the loop's time (on a loaded machine it may lag the wall clock)
        def pushed_state() -> dict[str, Any] | None:
            st: dict[str, Any] = c.get("/api/state").json()
            return st if np.linalg.norm(st["applied_n"]["left"]) > 5.0 else None

        state = wait_until(pushed_state, "the push never exceeded 5 N")
        assert state["switches"]["tau_vft"] is False and state["variant"] == "biman"
        assert np.abs(state["terms"]["tau_vft"]).max() == 0.0
        assert np.abs(state["terms"]["tau_biman"]).max() > 0.0
    finally:  # the later tests expect the entire controller
        c.post("/api/switches", json={"variant": "entire"})

    r = c.post("/api/switches", json={"variant": "entire"})
    assert r.status_code == 200 and r.json()["switches"]["tau_vft"] is True
    state = c.get("/api/state").json()  # the POST returned after the loop applied it
    assert state["variant"] == "entire"
    assert np.abs(state["terms"]["tau_vft"]).max() > 1e-3, "tau_vft stays zero during a push with the switch on"

    r = c.post("/api/switches", json={"variant": "rec"})
    assert r.json()["switches"] == {"tau_rec": True, "tau_biman": False, "tau_vft": False, "tau_hold": False}
    assert np.abs(c.get("/api/state").json()["terms"]["tau_biman"]).max() == 0.0
    assert c.post("/api/switches", json={"variant": "entire"}).status_code == 200


def test_scripted_push_metrics(server: Server) -> None:
    """Applied force reaches the peak; the controller's estimate is within 10 % of it."""
    c = server.client
    wait_until_quiet(server)
    duration = 1.5
    out = push(server, arm="left", direction=[0, 2, 0], peak_n=PEAK_N, start_s=0.2, duration_s=duration)
    assert out["direction"] == [0.0, 1.0, 0.0] and out["start_s"] == 0.2
    seen_applied, seen_estimated = [], []
    end_sim_t_s = out["sim_t_s"] + 0.2 + duration + 0.3  # the bump's end and a little more, in the loop's time
    deadline = time.monotonic() + HANG_S
    while True:
        m = c.get("/api/metrics").json()
        seen_applied.append(m["applied_n"])
        seen_estimated.append(m["estimated_n"])
        if m["sim_t_s"] >= end_sim_t_s:
            break
        assert time.monotonic() < deadline, "the loop did not reach the end of the push"
        time.sleep(0.05)
    applied = np.array(seen_applied)
    assert applied[:, 0].max() > 0.5 * PEAK_N  # the polled metrics saw the bump (polling is coarse under load)
    assert applied[:, 1].max() == 0.0  # nothing on the right arm
    wait_until_quiet(server)  # the bump has ended (the loop may lag the wall clock a little)

    h = c.get("/api/history").json()
    assert h["arms"] == ["left", "right"]
    after = np.array(h["t_s"]) >= out["sim_t_s"]  # the history also holds the previous tests' pushes
    a, e = np.array(h["applied_n"])[after], np.array(h["estimated_n"])[after]
    k = int(np.argmax(a[:, 0]))
    assert a[k, 0] == pytest.approx(PEAK_N, rel=0.02)
    events = c.get("/api/metrics").json()["events"]
    assert e[k, 0] == pytest.approx(a[k, 0], rel=0.10), (a[k - 5 : k + 5, 0], e[k - 5 : k + 5, 0], events)
    assert len(h["t_s"]) == len(h["e_abs_m"]) == len(h["terms"]) == len(h["applied_n"])
    assert all(v >= 0.0 for v in h["e_abs_m"])


def test_force_translation_is_selectable(server: Server) -> None:
    c = server.client
    assert c.get("/api/state").json()["vft_translation"] == "force"
    r = c.post("/api/switches", json={"vft_translation": "displacement"})
    assert r.status_code == 200 and r.json()["applied"] and r.json()["vft_translation"] == "displacement"
    assert c.get("/api/state").json()["vft_translation"] == "displacement"
    assert c.post("/api/switches", json={"vft_translation": "teleport"}).status_code == 422
    r = c.post("/api/switches", json={"vft_translation": "force"})
    assert r.json()["vft_translation"] == "force"


def test_gains_partial_update_and_validation(server: Server) -> None:
    c = server.client
    before = c.get("/api/gains").json()["gains"]
    assert set(before) >= {"K_q_nm_per_rad", "K_rel_pos_n_per_m", "D_abs_pos_ns_per_m"}
    r = c.post("/api/gains", json={"K_abs_pos_n_per_m": 30.0})
    assert r.status_code == 200 and r.json()["applied"]
    assert r.json()["gains"] == {**before, "K_abs_pos_n_per_m": 30.0}
    assert c.get("/api/state").json()["gains"]["K_abs_pos_n_per_m"] == 30.0
    bad = c.post("/api/gains", json={"K_rel_pos_n_per_m": 1e7})
    assert bad.status_code == 422 and "K_rel_pos_n_per_m" in bad.json()["detail"]  # the schema has the limits
    assert c.post("/api/gains", json={}).status_code == 400
    r = c.post("/api/gains", json={"K_abs_pos_n_per_m": before["K_abs_pos_n_per_m"]})
    assert r.json()["gains"] == before


def test_pause_resume_reset(server: Server) -> None:
    c = server.client
    r = c.post("/api/control", json={"action": "pause"})
    assert r.status_code == 200 and r.json()["paused"] is True
    t0 = c.get("/api/state").json()["sim_t_s"]
    wait_ticks(lambda: api_tick(c), 200)  # paused, the loop still ticks, but the simulation stands
    assert c.get("/api/state").json()["sim_t_s"] == t0
    assert c.post("/api/control", json={"action": "resume"}).json()["paused"] is False
    wait_ticks(lambda: api_tick(c), 100)
    assert c.get("/api/state").json()["sim_t_s"] > t0
    stopped = c.post("/api/control", json={"action": "stop"}).json()
    assert stopped["playing"] is False
    wait_ticks(lambda: api_tick(c), 100)
    assert c.get("/api/state").json()["traj_t_s"] == pytest.approx(stopped["traj_t_s"], abs=0.02)
    assert c.post("/api/control", json={"action": "play"}).json()["playing"] is True
    before = api_tick(c)
    reset = c.post("/api/control", json={"action": "reset"}).json()
    after = c.get("/api/state").json()  # the task started again: its time is at most the ticks since the reset
    assert reset["traj_t_s"] <= after["traj_t_s"] <= (after["tick"] - before + 1) * 0.001 + 1e-9
    assert any(e["kind"] == "reset" for e in c.get("/api/metrics").json()["events"])


# -- stored data ----------------------------------------------------------------------------------
@pytest.mark.slow
def test_recorded_run_downloads_with_the_log_columns(server: Server, columns: list[str]) -> None:
    c = server.client
    decimation = 5
    tick_before_start = api_tick(c)
    start = c.post("/api/runs/start", json={"decimation": decimation, "note": "api test"})
    assert start.status_code == 200, start.text
    run_id = start.json()["run_id"]
    tick_after_start = api_tick(c)
    assert c.get("/api/metrics").json()["recording"] == run_id
    tick_before_stop = wait_ticks(lambda: api_tick(c), 1000)  # one second of the loop's time
    stop = c.post("/api/runs/stop", json={"run_id": run_id})
    tick_after_stop = api_tick(c)
    assert stop.status_code == 200 and stop.json()["run_id"] == run_id and not stop.json()["recording"]
    meta = c.get(f"/api/runs/{run_id}").json()
    assert meta["note"] == "api test" and meta["decimation"] == decimation and meta["stopped_utc"]
    assert [col["name"] for col in meta["columns"]] == columns
    assert all(col["unit"] and col["description"] for col in meta["columns"])
    assert any(r["run_id"] == run_id for r in c.get("/api/runs").json()["runs"])

    r = c.get(f"/api/runs/{run_id}/csv")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/csv")
    assert r.headers["content-disposition"] == f'attachment; filename="{run_id}.csv"'
    rows = list(csv.reader(io.StringIO(r.text)))
    assert rows[0] == columns
    values = np.array(rows[1:], dtype=float)
    assert values.shape == (meta["rows"], len(columns))
    # every tick of the recording is there: the ticks between start and stop, within what the published
    # tick counter lags the loop (it is published at 60 Hz: SNAPSHOT_SLACK_TICKS covers a late one)
    least = (tick_before_stop - tick_after_start - SNAPSHOT_SLACK_TICKS) / decimation
    most = (tick_after_stop - tick_before_start + SNAPSHOT_SLACK_TICKS) / decimation
    assert least <= len(values) <= most + 1, (len(values), least, most)
    dt = np.diff(values[:, columns.index("t_s")])
    assert np.allclose(dt, decimation * 1e-3, atol=1e-4)  # consecutive, decimated ticks
    assert np.all(values[:, columns.index("tau_vft_on")] == 1.0)
    mcap = c.get(f"/api/runs/{run_id}/mcap", timeout=120.0)  # built in a child process first (app.server.artefacts)
    assert mcap.status_code == 200 and mcap.content.startswith(b"\x89MCAP0\r\n")
    assert mcap.headers["content-disposition"] == f'attachment; filename="{run_id}.mcap"'
    figure = c.get(f"/api/runs/{run_id}/figure.png", timeout=120.0)
    assert figure.status_code == 200 and figure.content.startswith(b"\x89PNG\r\n\x1a\n")
    assert figure.headers["content-type"] == "image/png"
    listed = next(r for r in c.get("/api/runs").json()["runs"] if r["run_id"] == run_id)
    assert (listed["mcap_url"], listed["figure_url"]) == (f"/api/runs/{run_id}/mcap", f"/api/runs/{run_id}/figure.png")
    again = c.post("/api/runs/stop", json={"run_id": run_id})  # stopping a finished run: its metadata
    assert again.status_code == 200 and not again.json()["recording"] and again.json()["meta"]["rows"] == meta["rows"]


def test_cmps_listing_detail_and_trajectory(server: Server) -> None:
    c = server.client
    listing = c.get("/api/cmps").json()
    assert listing["invalid"] == []
    (info,) = listing["cmps"]
    assert info["name"] == "cmp_6dof_2.50kg" and info["active"] and info["model_matches"]
    assert info["load_kg"] == 2.5 and info["n_kernels_q"] == 60 and info["n_joints"] == 12
    assert info["fit_rms_max_q_rad"] < 1e-3 and info["created_utc"] and info["model_hash"]
    detail = c.get("/api/cmps/cmp_6dof_2.50kg").json()
    w = detail["weights"]
    assert np.array(w["dmp_w"]).shape == (12, info["n_kernels_q"])
    assert np.array(w["torque_w"]).shape == (12, info["n_kernels_tau"])
    assert len(detail["joint_names"]) == 12 and set(detail["fit_rms"]) == {"q_rad", "tau_nm"}
    traj = c.get("/api/cmps/cmp_6dof_2.50kg/trajectory", params={"dt_s": 0.05}).json()
    t = np.array(traj["t_s"])
    assert t[0] == 0.0 and t[-1] >= info["duration_s"] and np.allclose(np.diff(t), 0.05)
    assert np.array(traj["q_d"]).shape == np.array(traj["tau_f"]).shape == (len(t), 12)
    assert np.isfinite(traj["q_d"]).all()


# -- latency (a benchmark: python -m pytest -m benchmark) -------------------------------------------
@pytest.mark.benchmark
def test_api_latency(server: Server) -> None:
    c = server.client
    for path in ("/api/health", "/api/state", "/api/metrics"):
        times = []
        for _ in range(30):
            t0 = time.perf_counter()
            assert c.get(path).status_code == 200
            times.append(time.perf_counter() - t0)
        p50, p90 = np.percentile(times, [50, 90]) * 1e3
        print(f"\nlatency {path}: p50 {p50:.1f} ms, p90 {p90:.1f} ms")
        assert p50 < 100.0, f"{path} answers in {p50:.0f} ms (median)"


# -- bad input ------------------------------------------------------------------------------------
JSON = {"content-type": "application/json"}
BAD_REQUESTS: list[tuple[str, str, str | None, set[int]]] = [
    # method, path, raw body, accepted statuses
    ("POST", "/api/push", '{"peak_n": 20,', {422}),
    ("POST", "/api/push", "not json at all", {422}),
    ("POST", "/api/push", '{"peak_n": NaN}', {422}),
    ("POST", "/api/push", '{"peak_n": Infinity}', {422}),
    ("POST", "/api/push", '{"peak_n": -Infinity}', {422}),
    ("POST", "/api/push", '{"peak_n": 1e999}', {422}),
    ("POST", "/api/push", '{"peak_n": 1e300}', {400}),
    ("POST", "/api/push", '{"peak_n": -5}', {400}),
    ("POST", "/api/push", '{"duration_s": -1}', {400}),
    ("POST", "/api/push", '{"duration_s": 0}', {400}),
    ("POST", "/api/push", '{"start_s": -1}', {422}),
    ("POST", "/api/push", '{"start_s": 1e300}', {422}),
    ("POST", "/api/push", '{"direction": [0, 0, 0]}', {400}),
    ("POST", "/api/push", '{"direction": [1e308, 1e308, 0]}', {422}),
    ("POST", "/api/push", '{"direction": [NaN, 1, 0]}', {422}),
    ("POST", "/api/push", '{"direction": [1, 2]}', {422}),
    ("POST", "/api/push", '{"arm": "middle"}', {422}),
    ("POST", "/api/push", '{"peak_n": "1", "duration_s": 0.05}', {200, 422}),  # lax numbers: fine either way
    ("POST", "/api/push", '{"extra": 1}', {422}),
    ("POST", "/api/push", "[]", {422}),
    ("POST", "/api/push", "[" * 5000 + "]" * 5000, {400, 422}),
    ("POST", "/api/switches", "{}", {422}),
    ("POST", "/api/switches", '{"tau_vft": "off"}', {422}),
    ("POST", "/api/switches", '{"variant": "nope"}', {422}),
    ("POST", "/api/switches", '{"variant": "rec", "tau_vft": true}', {422}),
    ("POST", "/api/gains", '{"K_q_nm_per_rad": -1}', {422}),
    ("POST", "/api/gains", '{"K_q_nm_per_rad": NaN}', {422}),
    ("POST", "/api/gains", '{"K_q_nm_per_rad": 1e308}', {422}),
    ("POST", "/api/gains", '{"K_q_nm_per_rad": true}', {422}),
    ("POST", "/api/gains", '{"K_q_nm_per_rad": "25"}', {422}),
    ("POST", "/api/gains", '{"K_q_nm_per_rad": 0}', {422}),
    ("POST", "/api/gains", '{"K_q_nm_per_rad": 5000}', {422}),
    ("POST", "/api/gains", '{"damping_ratio": 0}', {422}),
    ("POST", "/api/push", '{"peak_n": "20"}', {422}),
    ("POST", "/api/push", '{"peak_n": true}', {422}),
    ("POST", "/api/runs/start", '{"decimation": true}', {422}),
    ("POST", "/api/runs/start", '{"decimation": "10"}', {422}),
    ("POST", "/api/runs/stop", "{}", {422}),
    ("POST", "/api/runs/stop", '{"run_id": "not-a-run"}', {422}),
    ("POST", "/api/runs/stop", '{"run_id": "run-20000101-000000-abcdef"}', {404}),
    ("POST", "/api/gains", '{"unknown_gain": 1}', {422}),
    ("POST", "/api/control", '{"action": "explode"}', {422}),
    ("POST", "/api/runs/start", '{"decimation": 0}', {422}),
    ("POST", "/api/runs/start", '{"decimation": 1001}', {422}),
    ("POST", "/api/runs/start", '{"decimation": 2.5}', {422}),
    ("POST", "/api/runs/start", '{"note": "' + "x" * 201 + '"}', {422}),
    ("POST", "/api/runs/start", '{"note": "' + "x" * 20_000 + '"}', {413}),
    ("GET", "/api/runs/run-20000101-000000-abcdef", None, {404}),
    ("GET", "/api/runs/run-20000101-000000-abcdef/csv", None, {404}),
    ("GET", "/api/runs/not-a-run", None, {400}),
    ("GET", "/api/runs/not-a-run/csv", None, {400}),
    ("GET", "/api/runs/..%2F..%2Fetc%2Fpasswd/csv", None, {400, 404}),
    ("GET", "/api/runs/..%2F..%2Fetc%2Fpasswd", None, {400, 404}),
    ("GET", "/api/runs/%2E%2E%2F%2E%2E%2Fpyproject.toml/csv", None, {400, 404}),
    ("GET", "/api/runs/run-20000101-000000-abcdef%2F..%2F..%2Fx/csv", None, {400, 404}),
    ("GET", "/api/runs/" + "r" * 5000, None, {400, 404, 422}),
    ("GET", "/api/cmps/..%2Fx", None, {400, 404}),
    ("GET", "/api/cmps/..%2F..%2Fetc%2Fpasswd/trajectory", None, {400, 404}),
    ("GET", "/api/cmps/cmp_6dof_2.50kg.npz", None, {400}),
    ("GET", "/api/cmps/cmp_6dof_9.99kg", None, {404}),
    ("GET", "/api/cmps/cmp_6dof_9.99kg/trajectory", None, {404}),
    ("GET", "/api/cmps/cmp_6dof_2.50kg/trajectory?dt_s=0", None, {422}),
    ("GET", "/api/cmps/cmp_6dof_2.50kg/trajectory?dt_s=nan", None, {422}),
    ("GET", "/api/cmps/cmp_6dof_2.50kg/trajectory?dt_s=abc", None, {422}),
    ("GET", "/static/..%2F..%2Fpyproject.toml", None, {400, 404}),
    ("GET", "/api/nothing-here", None, {404}),
    ("DELETE", "/api/push", None, {405, 415}),  # the JSON-body check comes first
]


@pytest.mark.parametrize(("method", "path", "body", "statuses"), BAD_REQUESTS, ids=lambda v: str(v)[:40])
def test_bad_input_is_refused(server: Server, method: str, path: str, body: str | None, statuses: set[int]) -> None:
    r = server.client.request(method, path, content=body, headers=JSON if body is not None else None)
    assert r.status_code in statuses, f"{method} {path} {body!r:.60}: {r.status_code} {r.text[:300]}"
    if r.status_code >= 400 and r.headers.get("content-type", "").startswith("application/json"):
        assert isinstance(r.json()["detail"], str) and r.json()["detail"]
    assert "root:" not in r.text  # nothing of /etc/passwd


def test_non_json_content_type_is_refused(server: Server) -> None:
    r = server.client.post("/api/push", content='{"peak_n": 20}', headers={"content-type": "text/plain"})
    assert r.status_code == 415


def test_server_still_healthy_after_bad_input(server: Server) -> None:
    wait_until_quiet(server)
    wait_ticks(server.tick, 1000)  # the loop goes on (its rate is a benchmark: test_loop_rate_after_the_tests)
    health = server.client.get("/api/health").json()
    assert health["status"] == "running" and health["ready"], health
    loop = server.client.get("/api/metrics").json()["loop"]
    print(f"loop: {json.dumps(loop)}")
    events = server.client.get("/api/metrics").json()["events"]
    assert not [e for e in events if e["kind"] in ("command_error", "divergence")], events
    assert server.proc.poll() is None
    assert "Traceback" not in server.log_text()


@pytest.mark.benchmark
def test_loop_rate_after_the_tests(server: Server) -> None:
    """The loop keeps its 1 kHz on this machine (a figure of the machine's load: a benchmark, not a test)."""
    rates = []
    for _ in range(10):  # the rate is measured over the last ~2 s; a loaded machine may dip for a moment
        rates.append(server.client.get("/api/health").json()["loop_rate_hz"])
        if rates[-1] > 900.0:
            break
        time.sleep(0.5)
    print(f"\nloop rate: {', '.join(f'{r:.1f}' for r in rates)} Hz")
    assert max(rates) > 900.0


def test_bad_files_never_make_500s_nor_show_server_paths(server: Server) -> None:
    """The finding: one run-metadata file with wrong types broke GET /api/runs; errors carried paths."""
    c = server.client
    runs = server.data / "runs"
    broken_id = "run-20200101-000000-bad000"
    (runs / f"{broken_id}.json").write_text(json.dumps({"run_id": broken_id, "rows": "many", "decimation": True}))
    (runs / "run-20200101-000001-bad001.json").write_text("{ not json")
    (server.data / "cmp_6dof_9.00kg.npz").write_bytes(b"not an npz file")
    try:
        listing = c.get("/api/runs")
        assert listing.status_code == 200
        assert {b["name"] for b in listing.json()["broken"]} == {f"{broken_id}.json", "run-20200101-000001-bad001.json"}
        assert all(r["run_id"] != broken_id for r in listing.json()["runs"])
        one = c.get(f"/api/runs/{broken_id}")
        assert one.status_code == 409 and "wrong type" in one.json()["detail"]
        assert c.get(f"/api/runs/{broken_id}/csv").status_code == 409
        missing = c.get("/api/runs/run-20200101-000002-abcdef")
        assert missing.status_code == 404
        assert not any(r["run_id"] in missing.text for r in listing.json()["runs"])  # no other run ids
        cmps = c.get("/api/cmps")
        assert cmps.status_code == 200 and [p["name"] for p in cmps.json()["invalid"]] == ["cmp_6dof_9.00kg"]
        bad_cmp = c.get("/api/cmps/cmp_6dof_9.00kg")
        assert bad_cmp.status_code == 409
        for r in (listing, one, missing, cmps, bad_cmp, c.get("/api/health")):
            assert str(server.data) not in r.text and str(server.data.resolve()) not in r.text
            assert "/tmp/" not in r.text
    finally:
        for path in (runs / f"{broken_id}.json", runs / "run-20200101-000001-bad001.json"):
            path.unlink()
        (server.data / "cmp_6dof_9.00kg.npz").unlink()


# -- only the user's own browser drives the robots ------------------------------------------------
FOREIGN = "http://evil.example"


def handshake_status(client: SceneClient) -> int:
    """The HTTP status of a scene websocket handshake (101 when it is accepted)."""

    async def attempt() -> int:
        try:
            await client.connect()
        except websockets.InvalidStatus as exc:
            return int(exc.response.status_code)
        await client.close()
        return 101

    return asyncio.run(attempt())


def raw_handshake_status(port: int, host: str) -> int:
    """The status of a websocket handshake to /scene with a given Host header (written by hand: clients
    set Host from the URL)."""
    import base64

    import viser

    key = base64.b64encode(os.urandom(16)).decode()
    request = (
        f"GET /scene HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
        f"Sec-WebSocket-Protocol: viser-v{viser.__version__}\r\n\r\n"
    )
    with socket.create_connection(("127.0.0.1", port), timeout=5.0) as sock:
        sock.sendall(request.encode())
        status_line = sock.recv(4096).split(b"\r\n", 1)[0].decode()
    return int(status_line.split()[1])


def test_a_foreign_host_is_refused_on_http_and_on_the_websocket(server: Server) -> None:
    """DNS rebinding: a page of evil.example whose name now resolves to 127.0.0.1."""
    r = server.client.get("/api/health", headers={"Host": f"evil.example:{server.port}"})
    assert r.status_code == 403 and "Host" in r.json()["detail"]
    r = server.client.post("/api/control", json={"action": "pause"}, headers={"Host": "evil.example"})
    assert r.status_code == 403 and not server.client.get("/api/state").json()["paused"]
    assert raw_handshake_status(server.port, host=f"evil.example:{server.port}") == 403
    assert raw_handshake_status(server.port, host=f"127.0.0.1:{server.port}") == 101
    assert server.client.get("/api/health", headers={"Host": f"localhost:{server.port}"}).status_code == 200


def test_a_foreign_origin_can_neither_push_nor_record(server: Server) -> None:
    """The finding: from a foreign origin we pushed the left arm with 50 N and started a recording."""
    wait_until_quiet(server)
    c = server.client
    foreign = {"Origin": FOREIGN}
    r = c.post("/api/push", json={"arm": "left", "peak_n": 50.0, "duration_s": 1.0}, headers=foreign)
    assert r.status_code == 403 and "Origin" in r.json()["detail"]
    assert c.post("/api/runs/start", json={}, headers=foreign).status_code == 403
    assert c.post("/api/runs/start", json={}, headers={"Origin": "null"}).status_code == 403
    assert c.post("/api/runs/start", json={}, headers={"Sec-Fetch-Site": "cross-site"}).status_code == 403
    wait_ticks(server.tick, 300)
    metrics = c.get("/api/metrics").json()
    assert max(metrics["applied_n"]) == 0.0 and metrics["recording"] is None
    own = {"Origin": f"http://127.0.0.1:{server.port}"}  # the landing page itself may
    assert c.post("/api/control", json={"action": "resume"}, headers=own).status_code == 200
    assert c.get("/api/runs/run-20000101-000000-abcdef", headers=foreign).status_code == 404  # reads are not state


def test_a_cross_site_form_cannot_stop_a_recording(server: Server) -> None:
    """The finding: POST /api/runs/stop took no body, so a cross-site HTML form could call it."""
    c = server.client
    run_id = c.post("/api/runs/start", json={"decimation": 50}).json()["run_id"]
    try:
        form = {"content-type": "application/x-www-form-urlencoded"}
        assert c.post("/api/runs/stop", content=f"run_id={run_id}", headers=form).status_code == 415
        assert c.post("/api/runs/stop", content="", headers={"content-type": "text/plain"}).status_code == 415
        assert c.get("/api/metrics").json()["recording"] == run_id
    finally:
        assert c.post("/api/runs/stop", json={"run_id": run_id}).status_code == 200


def test_the_scene_websocket_refuses_foreign_origins_at_the_handshake(server: Server) -> None:
    assert handshake_status(SceneClient(server.port, origin=FOREIGN)) == 403
    assert handshake_status(SceneClient(server.port, origin="null")) == 403
    assert handshake_status(SceneClient(server.port)) == 101  # the page's own origin


def test_the_scene_is_served_on_the_main_port(server: Server) -> None:
    health = server.client.get("/api/health").json()
    assert health["scene_url"] == f"http://127.0.0.1:{server.port}/scene/"
    page = server.client.get("/scene/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html") and "<html" in page.text
    assert server.client.get("/scene", follow_redirects=False).status_code == 307


def test_the_internal_scene_port_refuses_direct_connections(server: Server) -> None:
    """A page in the user's browser can reach 127.0.0.1:<internal port> too: only the proxy may use it
    (refused in the handshake: no message of such a connection reaches viser)."""
    import viser
    from websockets.asyncio.client import connect

    async def direct() -> int | None:
        try:
            async with connect(
                f"ws://127.0.0.1:{server.viser_port}", subprotocols=[f"viser-v{viser.__version__}"], proxy=None
            ) as ws:  # type: ignore[list-item]
                await ws.send(msgspec.msgpack.encode(CAMERA_MESSAGE))
        except websockets.InvalidStatus as exc:
            return exc.response.status_code
        return None

    assert asyncio.run(direct()) == 403
    assert httpx.get(f"http://127.0.0.1:{server.viser_port}/", timeout=5.0).status_code == 403


def test_six_concurrent_recording_clients_get_one_recording_and_their_own_answers(server: Server) -> None:
    """The finding: 5 of 24 concurrent start replies named another client's run. One recording at a time now."""
    for _ in range(4):  # 24 starts in all, as in the finding
        barrier = threading.Barrier(6)
        answers: list[httpx.Response] = []

        def start(barrier: threading.Barrier = barrier, answers: list[httpx.Response] = answers) -> None:
            with loop_ready_client(server.base) as own:
                barrier.wait(timeout=10.0)
                r = own.post("/api/runs/start", json={"decimation": 100, "note": "concurrent"})
            answers.append(r)  # list.append is atomic

        threads = [threading.Thread(target=start) for _ in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=20.0)
        codes = sorted(r.status_code for r in answers)
        # a loaded machine: the loop may not acknowledge a start in time, which is then rolled back (503), and
        # its place is free again for a start that comes after it; one recording at a time either way
        late = [r.json()["detail"] for r in answers if r.status_code == 503]
        assert all("acknowledge" in detail for detail in late), late
        assert codes.count(200) <= 1 and codes.count(200) + codes.count(409) + len(late) == 6, [
            r.text[:200] for r in answers
        ]
        if 200 not in codes:
            assert late, [r.text[:200] for r in answers]
            wait_until(lambda: server.client.get("/api/metrics").json()["recording"] is None, "no roll-back")
            continue
        (winner,) = [r.json() for r in answers if r.status_code == 200]
        assert winner["meta"]["run_id"] == winner["run_id"] == server.client.get("/api/metrics").json()["recording"]
        for r in answers:
            if r.status_code == 409:
                assert "one recording at a time" in r.json()["detail"] and winner["run_id"] not in r.json()["detail"]
        stop = server.client.post("/api/runs/stop", json={"run_id": winner["run_id"]})
        assert stop.status_code == 200 and not stop.json()["recording"] and stop.json()["meta"]["stopped_utc"]


@pytest.mark.slow
def test_a_nan_slider_message_breaks_nothing(server: Server) -> None:
    """The finding: a NaN from the Handle k slider was shared by all clients; then every other drag gave 0 N,
    a drag in progress kept its last force, and pose updates dropped to 6/s."""
    wait_until_quiet(server)
    # the arms hold still, so the handle's offset from the TCP (and the force it pulls with) is known
    set_playing(server.client, False)
    wait_ticks(server.tick, 500)
    tcp = server.client.get("/api/state").json()["tcp_m"]["left"]
    gains = server.client.get("/api/gains").json()["gains"]

    async def scenario() -> dict[str, Any]:
        a, b = SceneClient(server.port), SceneClient(server.port)
        for c in (a, b):
            await c.connect()
            await c.send_camera()
        await a.wait_for_gui(HANDLE_K_LABEL)
        await a.wait_for_gui("K_q [Nm/rad]")
        await b.wait_for_control("/left/handle")
        for value in (float("nan"), float("inf"), -5.0, 1e9):
            await a.set_gui(HANDLE_K_LABEL, value)
            await a.set_gui("K_q [Nm/rad]", value)
        await a.receive(0.5)
        held = (tcp[0], tcp[1] + 0.05, tcp[2])  # 5 cm: 10 N at B's own 200 N/m
        await b.drag("/left/handle", held, "start")
        await b.drag("/left/handle", held)
        windows, deadline = 0, time.monotonic() + HANG_S
        while windows < 10 and time.monotonic() < deadline:  # pose updates keep flowing to B
            windows += await b.receive(0.5)
        during = server.client.get("/api/metrics").json()
        await b.drag("/left/handle", held, "end")
        await b.receive(0.5)
        deadline = time.monotonic() + HANG_S
        while (after := server.client.get("/api/metrics").json())["applied_n"][0] != 0.0:
            if time.monotonic() > deadline:
                break  # the assertion below says what remained
            await b.receive(0.05)
        for c in (a, b):
            await c.close()
        return {"during": during, "after": after, "windows": windows}

    try:
        out = asyncio.run(scenario())
    finally:
        played = ready_request(server.client, "POST", "/api/control", json={"action": "play"})
        assert played.status_code == 200 and played.json()["playing"] is True, played.text
    applied = out["during"]["applied_n"][0]
    assert 1.0 < applied < 11.0, out["during"]  # B's drag pulls (at most 10 N at 200 N/m; the arm yields)
    assert out["after"]["applied_n"][0] == 0.0  # and the release removes it
    assert out["windows"] >= 10  # pose updates kept flowing (the scene's rate is the bench's to measure)
    assert server.client.get("/api/gains").json()["gains"] == gains  # the gain slider refused every value
    health = server.client.get("/api/health").json()
    assert health["ready"], health


@pytest.mark.slow
def test_a_server_bound_beyond_loopback_needs_its_token_from_everyone(server: Server, tmp_path: Path) -> None:
    """Bound to 0.0.0.0 (tested over 127.0.0.1 only): the URL with ?token= is printed; without it 401/403."""
    data = tmp_path / "data"
    data.mkdir()
    for cmp_file in server.data.glob("cmp_*.npz"):
        shutil.copy(cmp_file, data / cmp_file.name)
    port, viser_port = free_port(), free_port()
    token = "a-test-token-0123456789"
    cmd = [*serve_command(port, viser_port, data)]
    cmd[cmd.index("serve") + 1 : cmd.index("serve") + 1] = ["--host", "0.0.0.0"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "BIMANUAL_CMP_TOKEN": token}
    log = tmp_path / "server.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=out, env=env)
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, timeout=10.0) as c:
            deadline = time.monotonic() + START_TIMEOUT_S
            while time.monotonic() < deadline:  # a ceiling for a hang: the assertions below say what is missing
                with contextlib.suppress(httpx.TransportError):
                    if c.get("/api/health", headers={"Authorization": f"token {token}"}).json().get("ready"):
                        break
                time.sleep(0.2)
            text = log.read_text()
            assert f"landing page: http://127.0.0.1:{port}/?token={token}" in text
            assert "warning: bound to 0.0.0.0" in text
            assert c.get("/api/health").status_code == 401
            assert c.get("/").status_code == 401
            assert c.get("/api/health", params={"token": "wrong-token"}).status_code == 403
            assert c.post("/api/control", json={"action": "pause"}).status_code == 401
            first = c.get("/", params={"token": token})
            assert first.status_code == 200 and "bimanual_cmp_token" in first.headers["set-cookie"]
            assert "HttpOnly" in first.headers["set-cookie"] and "SameSite=Strict" in first.headers["set-cookie"]
            with httpx.Client(base_url=base, timeout=10.0, cookies={"bimanual_cmp_token": token}) as browser:
                assert browser.get("/api/health").json()["ready"]
                assert browser.post("/api/control", json={"action": "resume"}).status_code == 200
                assert browser.get("/api/health", headers={"Host": "evil.example"}).status_code == 403
            assert handshake_status(SceneClient(port)) == 403  # the websocket needs it too
            assert handshake_status(SceneClient(port, token="wrong-token")) == 403
            assert handshake_status(SceneClient(port, token=token)) == 101
    finally:
        stop_server(proc)


def test_the_token_comes_from_the_flag_the_environment_or_is_generated(monkeypatch: pytest.MonkeyPatch) -> None:
    from app.server.app import resolve_token

    monkeypatch.delenv("BIMANUAL_CMP_TOKEN", raising=False)
    assert resolve_token("127.0.0.1", None) is None  # loopback: no token unless asked for
    assert resolve_token("127.0.0.1", "given-token") == "given-token"
    generated = resolve_token("0.0.0.0", None)
    assert generated is not None and len(generated) >= 24 and generated != resolve_token("0.0.0.0", None)
    monkeypatch.setenv("BIMANUAL_CMP_TOKEN", "from-the-env")
    assert resolve_token("0.0.0.0", None) == "from-the-env"
    assert resolve_token("::", "flag-wins-here") == "flag-wins-here"


@pytest.mark.parametrize(
    "args",
    [
        ["--token", "short"],
        ["--token", "has space in it"],
        ["--allow-host", "*"],
        ["--host", "http://x"],
        ["--run-max-mb", "0"],
        ["--run-max-s", "nan"],
        ["--runs-keep", "0"],
        ["--runs-keep-mb", "-1"],
        ["--run-min-free-mb", "abc"],
    ],
    ids=lambda a: " ".join(a),
)
def test_serve_refuses_bad_flags_before_starting(args: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        cli_main(["serve", *args])
    assert exit_.value.code == 2
    assert "error:" in capsys.readouterr().err


@pytest.mark.parametrize(("args", "shadows"), [([], True), (["--no-shadows"], False)])
def test_serve_passes_its_flags_on_to_the_server(
    args: list[str], shadows: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    given: list[ServeOptions] = []
    monkeypatch.setattr("app.server.app.serve", lambda options: given.append(options) or 0)
    assert cli_main(["serve", "--port", "8123", "--max-scene-clients", "3", *args]) == 0
    (options,) = given
    assert (options.port, options.max_scene_clients, options.shadows) == (8123, 3, shadows)


# -- the process ----------------------------------------------------------------------------------
# The refusals happen before anything starts, so they run in-process through the CLI (fast); in a
# thread, so that a server that wrongly starts fails the test instead of blocking it.
def cli_serve(args: list[str], timeout_s: float = HANG_S) -> int:
    result: list[int | BaseException] = []

    def run() -> None:
        try:
            result.append(cli_main(["serve", *args]))
        except BaseException as exc:  # reported by the test, not lost in the thread
            result.append(exc)

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(timeout_s)
    assert result, f"serve {args} did not refuse to start within {timeout_s} s"
    if isinstance(result[0], BaseException):
        raise result[0]
    return result[0]


def test_busy_port_is_refused(server: Server, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cli_serve(["--port", str(server.port), "--viser-port", str(free_port()), "--data", str(tmp_path)])
    assert code == 2
    assert f"cannot listen on 127.0.0.1:{server.port}" in capsys.readouterr().err


class BusyScene:
    """Stands in for app.server.scene.SceneServer when its port is taken (start raises RuntimeError)."""

    def __init__(self, state: object, host: str, port: int, n_rigs: int = 1, shadows: bool = True) -> None:
        self.port = port

    def start(self) -> int:
        raise RuntimeError(f"port {self.port} is busy")

    def stop(self) -> None:
        pass


def test_busy_scene_port_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "app.server.scene", types.SimpleNamespace(SceneServer=BusyScene))
    port, viser_port = free_port(), free_port()
    code = cli_serve(["--port", str(port), "--viser-port", str(viser_port), "--data", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert f"port {viser_port} is busy" in err and "--viser-port" in err
    with socket.socket() as s:  # the API port was released again
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))


def test_unwritable_data_folder_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    code = cli_serve(["--port", str(free_port()), "--viser-port", str(free_port()), "--data", str(blocker)])
    assert code == 2
    assert "not writable" in capsys.readouterr().err


@pytest.mark.slow
def test_ctrl_c_stops_and_completes_the_recording(data_copy: Path, tmp_path: Path, columns: list[str]) -> None:
    """SIGINT ends the server with 0, and the open run log is complete (a server of its own: it ends it)."""
    with ready_server(data_copy, tmp_path / "server.log") as server:
        ctrl_c_while_recording(server, columns)


def ctrl_c_while_recording(server: Served, columns: list[str]) -> None:
    run_id = server.client.post("/api/runs/start", json={"decimation": 10}).json()["run_id"]
    wait_ticks(server.tick, 500)
    server.proc.send_signal(signal.SIGINT)
    assert server.proc.wait(timeout=20) == 0, server.log_text()
    meta = json.loads((server.data / "runs" / f"{run_id}.json").read_text())
    assert meta["stopped_utc"] is not None
    text = (server.data / "runs" / f"{run_id}.csv").read_text()
    assert text.endswith("\n")
    lines = text.splitlines()
    assert lines[0].split(",") == columns and len(lines) - 1 == meta["rows"] > 0
    assert all(math.isfinite(float(v)) for v in lines[-1].split(","))
    log = server.log_text()
    assert f"closed the recording {run_id}" in log and "stopped" in log


@pytest.mark.slow
def test_the_scene_sends_a_pose_only_when_it_moved_beyond_the_deadband(server: Server) -> None:
    """The finding: with the trajectory stopped, the held arms' sub-pixel tremor still sent about 300 pose
    messages a second to every browser, each a redraw (software WebGL: a whole core). Now a node's pose is
    sent only when it moved by more than POSE_DEADBAND_M (a quaternion component by POSE_DEADBAND) since
    the last one sent: every two messages of one node, stopped and playing, differ by more (whatever the
    machine's load, which changes how many come); and playing, the bodies do move."""
    wait_until_quiet(server)
    set_playing(server.client, False)
    wait_ticks(server.tick, 1000)

    async def pose_messages(ticks: int) -> dict[tuple[str, str], list[np.ndarray]]:
        c = SceneClient(server.port)
        await c.connect()
        await c.send_camera()
        await c.wait_for_gui("K_q [Nm/rad]")  # the scene is built and this client has its handles
        await c.receive(0.5)
        sent: dict[tuple[str, str], list[np.ndarray]] = {}
        start, deadline = server.tick(), time.monotonic() + HANG_S
        while server.tick() < start + ticks and time.monotonic() < deadline:
            try:
                data = await asyncio.wait_for(c.ws.recv(), timeout=1.0)
            except asyncio.TimeoutError:
                continue
            for m in decode_window(data) if isinstance(data, bytes) else []:
                kind, name = str(m.get("type")), str(m.get("name", ""))
                if kind in ("SetPositionMessage", "SetOrientationMessage") and name.startswith("/robot/"):
                    value = m["position"] if kind == "SetPositionMessage" else m["wxyz"]
                    sent.setdefault((name, kind), []).append(np.asarray(value, dtype=float))
        await c.close()
        return sent

    try:
        still = asyncio.run(pose_messages(2000))
        set_playing(server.client, True)
        moving = asyncio.run(pose_messages(2000))
    finally:
        set_playing(server.client, True)
    assert moving, "no body moved while the trajectory played"
    for (name, kind), values in [*still.items(), *moving.items()]:
        band = POSE_DEADBAND_M if kind == "SetPositionMessage" else POSE_DEADBAND
        steps = [float(np.abs(b - a).max()) for a, b in itertools.pairwise(values)]
        assert all(step > 0.99 * band for step in steps), (name, kind, min(steps))


def test_the_scene_turns_viser_s_default_environment_map_off(server: Server) -> None:
    """A browser rendering WebGL in software spent about 5 s prefiltering viser's default HDRI before its
    first frame (every click waited behind it), for a picture that looked the same without it: the scene
    sends every client the message that turns it off."""

    async def environment_messages() -> list[dict[str, Any]]:
        c = SceneClient(server.port)
        await c.connect()
        await c.send_camera()
        found: list[dict[str, Any]] = []
        deadline = time.monotonic() + HANG_S
        while "K_q [Nm/rad]" not in c.gui and time.monotonic() < deadline:  # until the panel is built
            try:
                data = await asyncio.wait_for(c.ws.recv(), timeout=1.0)
            except asyncio.TimeoutError:
                continue
            messages = decode_window(data) if isinstance(data, bytes) else []
            c._note(messages)
            found += [m for m in messages if m.get("type") == "EnvironmentMapMessage"]
        await c.close()
        return found

    found = asyncio.run(environment_messages())
    assert found, "the scene sent no EnvironmentMapMessage: viser's default HDRI stays on"
    assert found[-1]["hdri_data"] is None
