"""Compare mode in a real browser: ``serve --compare rec,biman,entire``, a drag on the main rig's handle
in the scene, and the same applied force on every rig in /api/state; a screenshot of the three rigs
(out/compare_scene.png) and of the page's compare plots and live Table I (out/compare_page.png)."""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest
from serving import (
    CHROMIUM,
    HANG_S,
    REPO,
    UI_HANG_MS,
    chromium,
    ready_server,
    save_screenshot,
    set_playing,
    wait_frames,
    wait_ticks,
)
from test_browser_demo import Server, drag_handle

from app.server.scene.rigs import framing_points
from app.server.scene.server import framing_camera, home_points

if TYPE_CHECKING:
    from playwright.sync_api import Browser

pytestmark = [
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} is missing"),
    pytest.mark.slow,  # Chromium rendering three rigs in software
]
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
expect = sync_api.expect

VARIANTS = ("rec", "biman", "entire")
#: Snapshots with the drag's force to compare across the rigs while the handle is held.
HELD_SNAPSHOTS = 5


@pytest.fixture(scope="module")
def server(learned_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """``serve --compare rec,biman,entire`` on a copy of the session's learned data, its trajectory stopped."""
    tmp = tmp_path_factory.mktemp("compare")
    data = Path(shutil.copytree(learned_data, tmp / "data"))
    with ready_server(data, tmp / "server.log", poll_s=0.2, extra=("--compare", ",".join(VARIANTS))) as served:
        scene = served.health.get("scene_url") or f"http://127.0.0.1:{served.health['viser_port']}/"
        srv = Server(served.proc, served.client, served.base, scene, served.log)
        set_playing(served.client, False)
        yield srv


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with chromium() as b:
        yield b


def test_a_drag_on_the_main_rig_is_the_same_force_on_every_rig(browser: Browser, server: Server) -> None:
    state = server.state()
    assert [r["name"] for r in state["rigs"]] == list(VARIANTS)
    assert state["rigs"][0]["e_abs_m"] == state["e_abs_m"]  # the top-level fields are the main rig's
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    page = context.new_page()
    page.add_init_script(
        "window.__downs = []; window.addEventListener('pointerdown',"
        " e => window.__downs.push(performance.timeOrigin + e.timeStamp), true);"
    )
    page.goto(server.scene)
    expect(page.locator("canvas").first).to_be_visible(timeout=UI_HANG_MS)
    expect(page.get_by_text("Compare mode").first).to_be_visible(timeout=UI_HANG_MS)
    wait_frames(page)
    out = REPO / "out"
    out.mkdir(exist_ok=True)
    save_screenshot(page, out / "compare_scene.png")
    camera = framing_camera(framing_points(home_points(), len(VARIANTS)))
    seen: list[np.ndarray] = []  # per snapshot with the drag's force: every rig's force on the right arm

    def while_held() -> float:
        """Read the state while the handle is held, for a second of the loop's time at most."""
        state = server.state()
        end_tick, peak = state["tick"] + 1000, 0.0
        deadline = time.monotonic() + HANG_S
        while state["tick"] < end_tick and len(seen) < HELD_SNAPSHOTS:
            assert time.monotonic() < deadline, "the loop stopped ticking"
            forces = np.array([r["applied_n"]["right"] for r in state["rigs"]])
            if forces.shape[0] == len(VARIANTS) and np.linalg.norm(forces[0]) > 1.0:  # (a restarted loop: none yet)
                seen.append(forces)
            peak = max(peak, float(np.linalg.norm(forces[0]))) if forces.shape[0] else peak
            time.sleep(0.02)
            state = server.state()
        return peak

    # press and hold the main rig's right handle: while held, every rig reports the same force
    drag_handle(page, server, "right", camera, while_held)
    assert seen, f"no snapshot showed the drag's force; see {server.log}"
    for forces in seen:
        np.testing.assert_array_equal(forces[1:], np.broadcast_to(forces[0], forces[1:].shape))
    context.close()


def test_the_page_shows_every_rig_and_the_live_table(browser: Browser, server: Server) -> None:
    assert server.client.post("/api/control", json={"action": "play"}).status_code in (200, 202)  # 202: queued
    push = {"arm": "left", "direction": [0.0, 1.0, 0.0], "peak_n": 25.0, "start_s": 0.0, "duration_s": 0.6}
    assert server.client.post("/api/push", json=push).status_code in (200, 202)
    page = browser.new_page(viewport={"width": 1400, "height": 1400})
    page.goto(server.base + "/")
    expect(page.locator("#compare")).to_be_visible(timeout=UI_HANG_MS)
    rows = page.locator("#compare-table tbody tr")
    expect(rows).to_have_count(len(VARIANTS), timeout=UI_HANG_MS)
    expect(page.locator("#compare-table-note")).to_contain_text("push #", timeout=UI_HANG_MS)
    for name in VARIANTS:
        expect(page.locator("#compare-plots").get_by_text(name).first).to_be_visible(timeout=UI_HANG_MS)
    # both boxes from one layout (the side column grows as events come, moving everything below it)
    card_top, live_bottom = page.evaluate(
        """() => [document.querySelector('#compare').getBoundingClientRect().top,
                  document.querySelector('section.plots:not(#compare)').getBoundingClientRect().bottom]"""
    )
    assert card_top >= live_bottom, "the compare card overlaps the live plots"  # a row of its own
    wait_ticks(lambda: int(server.state()["tick"]), 2000)  # two seconds of the loop's plot rows more
    save_screenshot(page.locator("#compare"), REPO / "out" / "compare_page.png")
    metrics = server.get("/api/metrics")
    assert [r["name"] for r in metrics["rigs"]] == list(VARIANTS)
    assert metrics["rigs"][0]["last_push"]["pushes"] >= 1
    assert metrics["rigs"][1]["paper"]["rel_error_m"] == pytest.approx(0.0246)  # biman's Table I value
    page.close()
