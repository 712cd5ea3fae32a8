"""Fuzzing the real ``serve`` process over a socket: never a 5xx, and the loop survives.

- Schemathesis, positive and negative mode, every operation of the OpenAPI schema.
- Schemathesis on the run-id paths with a real run's id (recorded first), so that the code reading,
  streaming and exporting a run is reached, not only random 404s.
- A fuzzer for the scene's GUI messages over the websocket: random values (NaN, inf, huge, wrong
  types, unknown choices) for every GUI input a browser is sent, and random drags.

Afterwards the loop must still be ready, ticking, and the gains within their bounds.
"""

from __future__ import annotations

import asyncio
import os
import random
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.generation import GenerationMode
from serving import HANG_S, serve_command, stop_server, wait_for_value, wait_until

from app.bench.server import SceneClient, free_port
from app.cmp.store import cmp_filename
from app.control import GAIN_LIMITS

REPO = Path(__file__).resolve().parent.parent
START_TIMEOUT_S = HANG_S  # a first start may compile the law
#: One request's timeout [s]: an export (MCAP, figure) is built in a child process first, which takes
#: tens of seconds on a loaded machine (and is cached after).
CALL_TIMEOUT_S = 120.0
#: Hypothesis' deadline per example: generous (a loaded machine), but a hang ends the run.
EXAMPLE_DEADLINE = timedelta(seconds=300)


@dataclass
class Served:
    proc: subprocess.Popen[bytes]
    base: str
    port: int
    log: Path


@pytest.fixture(scope="module")
def served(short_cmp, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:  # type: ignore[no-untyped-def]
    tmp = tmp_path_factory.mktemp("fuzz")
    data, log = tmp / "data", tmp / "server.log"
    data.mkdir()
    short_cmp[0].save(data / cmp_filename(2.5, False))
    port, viser_port = free_port(), free_port()
    with log.open("wb") as out:
        proc = subprocess.Popen(
            serve_command(port, viser_port, data), cwd=REPO, stdout=out, stderr=out, env={**os.environ}
        )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not ready(base):
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text(errors="replace")
            time.sleep(0.2)
        yield Served(proc, base, port, log)
    finally:
        stop_server(proc)


def ready(base: str) -> bool:
    try:
        return bool(httpx.get(f"{base}/api/health", timeout=5.0).json().get("ready"))
    except (httpx.HTTPError, ValueError):
        return False


def server_error(response: Any) -> str | None:
    """A description of a response that is a server error (a 503 saying the loop stalls is not one)."""
    if response.status_code < 500:
        return None
    if response.status_code == 503 and "control loop" in response.text:
        return None  # health told the truth about a busy machine; not a bug of the request
    return f"{response.status_code} {response.text[:200]}"


def fuzz_operation(
    base: str,
    operation: Any,
    mode: GenerationMode,
    examples: int,
    failures: list[str],
    path_parameters: dict[str, str] | None = None,
) -> list[int]:
    """Call one operation with schemathesis' generated requests (path_parameters, if given, replace the
    generated ones); the status codes, each server error appended to failures. Unsatisfiable when the
    mode can generate nothing for it."""
    statuses: list[int] = []

    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(
        max_examples=examples, deadline=EXAMPLE_DEADLINE, suppress_health_check=list(HealthCheck), derandomize=True
    )
    def fuzz(case) -> None:  # type: ignore[no-untyped-def]
        case.path_parameters.update(path_parameters or {})
        response = case.call(base_url=base, timeout=CALL_TIMEOUT_S)
        statuses.append(response.status_code)
        if (problem := server_error(response)) is not None:
            failures.append(f"{case.method} {case.formatted_path}: {problem}")

    fuzz()
    return statuses


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE], ids=lambda m: m.value)
@pytest.mark.slow
def test_no_request_makes_a_server_error(served: Served, mode: GenerationMode) -> None:
    schema = schemathesis.openapi.from_url(f"{served.base}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 17  # every endpoint of the API is fuzzed
    failures: list[str] = []
    statuses: list[int] = []
    fuzzed: list[str] = []
    for operation in operations:
        try:
            statuses += fuzz_operation(served.base, operation, mode, 8, failures)
        except Unsatisfiable:  # negative mode: an operation without parameters or body has nothing to break
            assert mode is GenerationMode.NEGATIVE
            continue
        fuzzed.append(operation.path)
    assert not failures, failures
    assert len(fuzzed) >= (8 if mode is GenerationMode.NEGATIVE else len(operations))
    assert len(statuses) > 5 * len(fuzzed)  # many requests really went through
    if mode is GenerationMode.NEGATIVE:
        assert sum(400 <= code < 500 for code in statuses) > len(statuses) / 2  # and were refused
    else:
        assert sum(code == 200 for code in statuses) > len(operations)


def metrics(base: str, timeout_s: float = 60.0) -> dict[str, Any]:
    """/api/metrics once the loop answers (an overloaded machine stalls it for moments: 503, health's truth)."""
    deadline = time.monotonic() + timeout_s
    while True:
        r = httpx.get(f"{base}/api/metrics", timeout=10.0)
        if r.status_code == 200 or time.monotonic() > deadline:
            assert r.status_code == 200, r.text[:300]
            out: dict[str, Any] = r.json()
            return out
        time.sleep(0.2)


def stop_open_recording(base: str) -> None:
    """The stateless fuzzing may have left a recording open (one at a time: starts would all be 409)."""
    recording = metrics(base)["recording"]
    if recording is not None:
        assert httpx.post(f"{base}/api/runs/stop", json={"run_id": recording}, timeout=10.0).status_code == 200


def record_a_run(base: str) -> str:
    """A short finished recording's id (started, then stopped once the loop has written some rows)."""
    stop_open_recording(base)
    # the stateless fuzzing may have left the simulation paused: a paused loop ticks but records no row
    resumed = httpx.post(f"{base}/api/control", json={"action": "resume"}, timeout=CALL_TIMEOUT_S)
    assert resumed.status_code in (200, 202, 503), resumed.text[:300]  # 202: queued; 503: stalled a moment
    wait_until(lambda: state(base).get("paused") is False, "the simulation stayed paused")
    start = wait_for_value(
        lambda: httpx.post(f"{base}/api/runs/start", json={}, timeout=CALL_TIMEOUT_S),
        lambda r: r.status_code != 503,  # a loop stalled for a moment: the start was rolled back
        "the loop never acknowledged a start",
    )
    assert start.status_code == 200, start.text[:300]
    run_id: str = start.json()["run_id"]
    sim_t = float(state(base)["sim_t_s"])
    wait_until(lambda: float(state(base)["sim_t_s"]) > sim_t + 0.2, "the simulation stopped stepping")
    r = httpx.post(f"{base}/api/runs/stop", json={"run_id": run_id}, timeout=CALL_TIMEOUT_S)
    assert r.status_code == 200, r.text[:300]
    # finished, with rows to export (the writer finishes off the loop thread, after the stop's answer)
    wait_until(
        lambda: (
            (m := httpx.get(f"{base}/api/runs/{run_id}", timeout=10.0).json()).get("stopped_utc")
            and (m.get("rows") or 0) > 0
        ),
        f"the run {run_id} did not finish with rows",
    )
    return run_id


def state(base: str) -> dict[str, Any]:
    """/api/state once the loop answers (see metrics); {} while it does not."""
    r = httpx.get(f"{base}/api/state", timeout=10.0)
    return dict(r.json()) if r.status_code == 200 else {}


@pytest.mark.slow
def test_the_run_operations_fuzzed_with_a_real_run_id_make_no_server_error(served: Served) -> None:
    """Every operation on a run's path gets a real run's id, the rest of its request generated: random ids
    only reach the 404s, this reaches the code that reads, streams and exports a run."""
    run_id = record_a_run(served.base)
    schema = schemathesis.openapi.from_url(f"{served.base}/openapi.json")
    operations = [op for op in (result.ok() for result in schema.get_all_operations()) if "{run_id}" in op.path]
    assert len(operations) >= 4  # the run, its CSV, its MCAP, its figure
    failures: list[str] = []
    answered = {
        op.path: fuzz_operation(served.base, op, GenerationMode.POSITIVE, 3, failures, {"run_id": run_id})
        for op in operations
    }
    assert not failures, failures
    assert all(200 in codes for codes in answered.values()) and len(answered) == len(operations), answered


def test_random_gui_messages_over_the_websocket_break_nothing(served: Served) -> None:
    """Every GUI input a browser is sent gets random and hostile values; drags go anywhere."""
    rng = random.Random(11)
    hostile: list[Any] = [float("nan"), float("inf"), -float("inf"), 1e308, -1e308, 0, -1, True, "abc", None, [], {}]

    async def fuzz() -> dict[str, Any]:
        clients = [SceneClient(served.port) for _ in range(2)]
        for c in clients:
            await c.connect()
            await c.send_camera()
        await clients[0].wait_for_gui("Handle k [N/m]", HANG_S)
        await clients[0].wait_for_gui("Joint", HANG_S)  # the panel's last input: the whole panel has come
        await clients[0].wait_for_control("/left/handle", HANG_S)
        labels = sorted(clients[0].gui)
        sent = 0
        for _ in range(300):
            c = rng.choice(clients)
            if rng.random() < 0.2 and c.controls:
                name = rng.choice(sorted(c.controls))
                position = tuple(rng.choice([rng.uniform(-2, 2), float("nan"), 1e12]) for _ in range(3))
                await c.drag(name, position, rng.choice(["start", "update", "update", "end"]))  # type: ignore[arg-type]
            else:
                label = rng.choice(labels)
                value = rng.choice([*hostile, rng.uniform(-1e4, 1e4), "force", "displacement"])
                if label in c.gui:
                    await c.set_gui(label, value)
            sent += 1
            if sent % 25 == 0:
                await c.receive(0.05)
        for c in clients:
            await c.drag("/left/handle", (0.0, 0.0, 0.0), "end")
            await c.drag("/right/handle", (0.0, 0.0, 0.0), "end")
        await clients[0].receive(1.0)
        windows, deadline = 0, time.monotonic() + HANG_S  # the scene still streams to a client
        while windows <= 10 and time.monotonic() < deadline:
            windows += await clients[1].receive(0.5)
        for c in clients:
            await c.close()
        return {"labels": labels, "sent": sent, "windows": windows}

    out = asyncio.run(fuzz())
    assert len(out["labels"]) >= 8 and out["sent"] == 300
    assert out["windows"] > 10  # the scene still streams to a client
    deadline = time.monotonic() + HANG_S
    while not ready(served.base):
        assert time.monotonic() < deadline, "the loop did not recover from the GUI fuzzing"
        time.sleep(0.2)
    gains = httpx.get(f"{served.base}/api/gains", timeout=5.0).json()["gains"]
    for name, value in gains.items():
        assert GAIN_LIMITS[name].low <= value <= GAIN_LIMITS[name].high, (name, value)
    # A scripted push the fuzz started (the panel's Push, with a random duration of up to 600 s) is
    # replaced by one that ends at once: what must not stay is a drag's force.
    end_push = {"arm": "left", "direction": [0.0, 0.0, 1.0], "peak_n": 0.0, "start_s": 0.0, "duration_s": 0.01}
    assert httpx.post(f"{served.base}/api/push", json=end_push, timeout=10.0).status_code in (200, 202)
    # every drag ended and both clients left (each release reaches the loop in order): nothing stays applied
    seen: list[Any] = []

    def released() -> bool:
        m = metrics(served.base)
        seen[:] = [m["applied_n"], [(e["kind"], e["message"]) for e in m["events"][-8:]]]
        return bool(m["applied_n"] == [0.0, 0.0])

    try:
        wait_until(released, "a force stayed applied after the fuzz")
    except AssertionError as exc:
        raise AssertionError(f"{exc}; the last forces and events: {seen}") from None


def test_a_note_over_the_cap_is_refused_before_anything_starts(served: Served) -> None:
    from app.server.runlog import MAX_NOTE_CHARS

    stop_open_recording(served.base)
    r = httpx.post(f"{served.base}/api/runs/start", json={"note": "x" * (MAX_NOTE_CHARS + 1)}, timeout=10.0)
    assert r.status_code == 422 and "note" in r.text, r.text[:300]
    assert metrics(served.base)["recording"] is None


def test_the_loop_survived_the_fuzzing(served: Served) -> None:
    assert served.proc.poll() is None
    first = metrics(served.base)["loop"]["ticks"]
    time.sleep(1.0)
    after = metrics(served.base)["loop"]["ticks"]
    assert after - first > 400  # still stepping (>400 Hz even on a busy machine)
    health = httpx.get(f"{served.base}/api/health", timeout=5.0).json()
    # the fuzzer may send POST /api/control {"action": "restart"} (a restart on request); any other
    # restart is the supervisor's, after a loop that died or hung
    events = httpx.get(f"{served.base}/api/events", timeout=30.0).json()["events"]
    restarts = [e["message"] for e in events if e["kind"] == "loop_restart"]
    requested = sum(m == "the control loop is restarted on request" for m in restarts)  # each kills the child
    died = sum(m.startswith("the control loop died") for m in restarts)
    assert health["ready"] and died == requested and health["loop_restarts"] == died, (health, restarts)
    log = served.log.read_text(errors="replace")
    assert f'File "{REPO / "app"}' not in log  # no traceback through our code (viser logs its own type casts)
