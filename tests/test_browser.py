"""The landing page and the 3D scene in a real browser: Playwright driving Debian's Chromium.

The server is the session's shared ``python -m app serve`` (conftest.shared_server, on the learned
data folder, so it starts without learning). The landing page is
loaded with ``?scene=0`` (no embedded scene) where the test is about the page itself: software
WebGL would otherwise keep both CPUs busy; the embedding and the scene get their own tests.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import httpx
import pytest
from serving import CHROMIUM, UI_HANG_MS, Served, api_tick, chromium, wait_ticks

if TYPE_CHECKING:
    from playwright.sync_api import Browser, Page


pytestmark = [
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} is missing (apt-get install -y chromium)"),
]
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
expect = sync_api.expect


@dataclass
class Server:
    """A running ``serve`` subprocess."""

    proc: subprocess.Popen[bytes]
    client: httpx.Client
    base: str
    scene_url: str | None
    log: Path
    errors: list[str] = field(default_factory=list)


@pytest.fixture(scope="module")
def server(shared_server: Served) -> Server:
    s = shared_server
    return Server(s.proc, s.client, s.base, s.health["scene_url"], s.log)


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with chromium() as b:
        yield b


@pytest.fixture()
def page(browser: Browser, server: Server) -> Iterator[Page]:
    """A fresh page at 1400x900 that collects console errors and uncaught exceptions in server.errors."""
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    pg = context.new_page()
    server.errors.clear()
    pg.on("console", lambda m: server.errors.append(f"console: {m.text}") if m.type == "error" else None)
    pg.on("pageerror", lambda e: server.errors.append(f"page error: {e}"))
    yield pg
    context.close()


def open_landing(page: Page, server: Server, query: str = "?scene=0") -> None:
    page.goto(f"{server.base}/{query}")
    expect(page.locator("#status")).to_have_attribute("data-status", "running", timeout=UI_HANG_MS)


@pytest.mark.slow
def test_landing_page_shows_live_metrics(page: Page, server: Server) -> None:
    open_landing(page, server)
    expect(page.locator("h1")).to_contain_text("Bimanual")
    page.wait_for_function("document.getElementById('m-rate').textContent !== '–'", timeout=UI_HANG_MS)
    first = page.locator("#m-time").inner_text()
    page.wait_for_function("t => document.getElementById('m-time').textContent !== t", arg=first, timeout=UI_HANG_MS)
    assert float(page.locator("#m-rate").inner_text()) > 0.0
    for cell in ("#m-eabs", "#m-erel", "#m-app-left", "#m-est-right"):
        float(page.locator(cell).inner_text())  # numbers, not placeholders
    for name in ("tau_rec", "tau_biman", "tau_vft"):
        box = page.locator(f"#sw-{name}")
        expect(box).to_be_visible()
        expect(box).to_be_enabled()
        expect(box).to_be_checked()
    assert server.errors == []


def test_switch_toggled_in_the_page_changes_the_server(page: Page, server: Server) -> None:
    open_landing(page, server)
    box = page.locator("#sw-tau_vft")
    expect(box).to_be_enabled(timeout=UI_HANG_MS)  # enabled once synced with the server
    expect(box).to_be_checked()
    with page.expect_response("**/api/switches") as response:
        box.click()
    assert response.value.status == 200
    assert server.client.get("/api/state").json()["switches"]["tau_vft"] is False
    expect(box).not_to_be_checked()
    with page.expect_response("**/api/switches"):
        box.click()
    switches = server.client.get("/api/state").json()["switches"]
    assert switches == {"tau_rec": True, "tau_biman": True, "tau_vft": True, "tau_hold": False}
    expect(page.locator("#message")).to_contain_text("entire")
    assert server.errors == []


def test_push_form_and_recording(page: Page, server: Server) -> None:
    open_landing(page, server)
    form = page.locator("#push-form")
    form.locator("input[name=peak_n]").fill("15")
    form.locator("input[name=duration_s]").fill("0.6")
    with page.expect_response("**/api/push") as response:
        form.locator("button[type=submit]").click()
    assert response.value.status in (200, 202)  # 202: queued while a loaded machine stalls the loop
    expect(page.locator("#message")).to_contain_text("push on the left arm")

    form.locator("input[name=peak_n]").fill("1e9")  # refused by the server, shown in the page
    with page.expect_response("**/api/push") as response:
        form.locator("button[type=submit]").click()
    assert response.value.status == 400
    expect(page.locator("#message")).to_contain_text("push refused")

    record = page.locator("#btn-record")
    with page.expect_response("**/api/runs/start"):
        record.click()
    expect(record).to_have_text("stop recording")
    wait_ticks(lambda: api_tick(server.client), 300)
    with page.expect_response("**/api/runs/stop"):
        record.click()
    expect(record).to_have_text("start recording")
    run_id = server.client.get("/api/runs").json()["runs"][0]["run_id"]
    link = page.locator(f"#runs a[href='/api/runs/{run_id}/csv']")
    expect(link).to_be_visible(timeout=UI_HANG_MS)
    assert server.client.get(f"/api/runs/{run_id}/csv").status_code == 200
    # the 400 of the refused push is the one console error the browser logs by itself
    assert [e for e in server.errors if "status of 400" not in e] == []


def test_landing_page_embeds_the_scene(page: Page, server: Server) -> None:
    if server.scene_url is None:
        pytest.skip("the server runs without the 3D scene (app/server/scene missing or failing)")
    open_landing(page, server, query="")
    url = server.scene_url  # on the main port
    expect(page.locator("#scene-frame iframe")).to_have_attribute("src", url, timeout=UI_HANG_MS)
    expect(page.locator("#scene-link")).to_have_attribute("href", url)
    expect(page.locator("#scene-link")).to_be_visible()


def test_scene_page_renders(page: Page, server: Server) -> None:
    if server.scene_url is None:
        pytest.skip("the server runs without the 3D scene (app/server/scene missing or failing)")
    page.goto(server.scene_url)
    canvas = page.locator("canvas").first
    expect(canvas).to_be_visible(timeout=UI_HANG_MS)
    box = canvas.bounding_box()
    assert box is not None and box["width"] > 300 and box["height"] > 300
    page.wait_for_timeout(1000)  # let the websocket deliver the scene
    assert [e for e in server.errors if e.startswith("page error")] == []
