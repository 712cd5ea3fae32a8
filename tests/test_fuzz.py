"""Property-based fuzzing of the whole API from its OpenAPI schema (schemathesis): never a 5xx.

The app runs in-process (ASGI) around a live session whose loop thread keeps stepping, so every
generated request, valid or not, goes through the same code as in the demo. Afterwards the loop must
still be running and the plant state finite.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

from app.cmp.store import cmp_filename
from app.server import STATIC_DIR
from app.server.api import create_app
from app.server.runlog import RunStore
from app.server.session import LiveSession
from app.server.state import ServerState


@pytest.fixture(scope="module")
def live(robot, short_cmp, short_reference, tmp_path_factory):  # type: ignore[no-untyped-def]
    data = tmp_path_factory.mktemp("fuzz")
    short_cmp[0].save(data / cmp_filename(2.5, False))
    state = ServerState(data_dir=data, runs=RunStore(data / "runs"))
    session = LiveSession(robot, short_cmp[0], state.runs, reference=short_reference)
    session.start()
    state.session, state.status = session, "running"
    yield create_app(state, STATIC_DIR), session
    session.stop()


def test_no_request_makes_a_server_error(live) -> None:  # type: ignore[no-untyped-def]
    schema = schemathesis.openapi.from_asgi("/openapi.json", live[0])
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 15  # every endpoint of the API is fuzzed
    failures: list[str] = []
    statuses: list[int] = []
    for operation in operations:

        @given(case=operation.as_strategy())
        @settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
        def fuzz(case) -> None:  # type: ignore[no-untyped-def]
            response = case.call()
            statuses.append(response.status_code)
            if response.status_code >= 500:
                failures.append(f"{case.method} {case.formatted_path}: {response.status_code} {response.text[:200]}")

        fuzz()
    assert not failures, failures
    assert len(statuses) > 5 * len(operations)  # many requests really went through
    assert any(400 <= code < 500 for code in statuses)  # including refused ones


def test_the_loop_survived_the_fuzzing(live) -> None:  # type: ignore[no-untyped-def]
    _, session = live
    assert session.running
    before = session.stats.ticks
    time.sleep(0.5)
    assert session.stats.ticks - before > 200  # still stepping (>400 Hz even on a busy CI machine)
    snap = session.snapshot()
    assert np.all(np.isfinite(snap.q)) and np.all(np.isfinite(snap.terms["tau_u"]))
