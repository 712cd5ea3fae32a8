"""The landing page names the loop's state with health's reason: learning, stalled, restarting, failed.

Found on main: a failed loop showed "error: unknown" (the page printed ``error``, the reason is in
``reason``) and a stalled or restarting one "learning the CMP… 100 %". The page is served by the real
app (in this process); Chromium's requests for /api/health are answered with each state's health.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from inprocess import served_app
from serving import CHROMIUM, UI_HANG_MS, chromium

HEALTH: dict[str, Any] = {
    "ready": False,
    "last_tick_age_s": None,
    "loop_restarts": 0,
    "learning_progress": 1.0,
    "error": None,
    "scene_url": None,
    "viser_port": None,
    "version": "0",
    "scene_clients": 0,
    "rate_hz": None,
}
CASES = [
    ("learning", "absent", "the live session is not ready: learning", "learning the CMP"),
    # the CMP learned, the law still compiling (a first start): what health says the server does
    (
        "learning",
        "absent",
        "the live session is not ready: compiling the control law (a first start; numba caches it)",
        "compiling the control law (a first start",
    ),
    ("stalled", "stalled", "the control loop has not ticked for 0.8 s", "stalled: the control loop has not ticked"),
    ("restarting", "restarting", "the loop process died; restarting it (2 of 3)", "restarting: the loop process died"),
    ("error", "failed", "the loop failed 3 times; POST /api/control restart", "error: the loop failed 3 times"),
]


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="no Chromium")
@pytest.mark.slow
def test_the_page_shows_healths_reason_for_every_loop_state(tmp_path: Path) -> None:
    with served_app(tmp_path) as served, chromium() as browser:
        page = browser.new_page()
        answer: dict[str, Any] = {}
        page.route(
            "**/api/health",
            lambda route: route.fulfill(status=200, content_type="application/json", body=json.dumps(answer)),
        )
        for status, loop, reason, shown in CASES:
            answer.clear()
            answer.update(HEALTH, status=status, loop=loop, reason=reason)
            page.goto(f"{served.base}/")
            page.wait_for_function(
                "(s) => document.getElementById('status-text').textContent.startsWith(s)", arg=shown, timeout=UI_HANG_MS
            )
            text = page.inner_text("#status-text")
            assert "unknown" not in text and (status == "learning" or reason in text), (status, text)
            assert status == "learning" or "learning the CMP" not in text, (status, text)
