"""The demo in a real browser (Playwright driving Debian's Chromium): drags, the scene panel, downloads, docs.

One ``python -m app serve`` subprocess serves every test. The trajectory is stopped first (the arms
hold still), so a handle's screen position follows from the scene's initial camera (framed from the
model, app.server.scene.server.framing_camera) and the TCP's position in ``/api/state``.

Also measured here: the latency from the browser's pointer event on a handle to the loop applying
that handle's force at the TCP (the loop's "drag" event carries its wall time; both clocks are this
machine's). It is printed and bounded loosely: the machine is shared.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import pytest
from serving import (
    CHROMIUM,
    HANG_S,
    REPO,
    SCENE_SETTLE_FRAMES,
    UI_HANG_MS,
    Served,
    chromium,
    set_playing,
    wait_frames,
    wait_until,
)

from app.robot import ARMS
from app.server.scene.meshes import HANDLE_SCALE as HANDLE_SCALE_M  # the drag handles' size [m]
from app.server.scene.server import CAMERA_FOV_RAD, framing_camera, home_points

if TYPE_CHECKING:
    from playwright.sync_api import Browser, Page

LATENCY_SAMPLES_PER_ARM = 8
LATENCY_VIEWPORT = (1400, 900)

pytestmark = [
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} is missing"),
    pytest.mark.slow,  # Chromium rendering the 3D scene in software
]
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
expect = sync_api.expect


@dataclass
class Server:
    proc: subprocess.Popen[bytes]
    client: httpx.Client
    base: str
    scene: str
    log: Path
    latency_ms: list[float] = field(default_factory=list)

    def get(self, path: str, **params: Any) -> dict[str, Any]:
        """A GET of the API, retried while the loop is briefly reported not ready (a shared machine)."""
        deadline = time.monotonic() + HANG_S
        while True:
            r = self.client.get(path, params=params)
            if r.status_code != 503 or time.monotonic() > deadline:
                assert r.status_code == 200, r.text
                out: dict[str, Any] = r.json()
                return out
            time.sleep(0.05)

    def state(self) -> dict[str, Any]:
        return self.get("/api/state")

    def events_after(self, seq: int) -> list[dict[str, Any]]:
        events: list[dict[str, Any]] = self.get("/api/events", after=seq)["events"]
        return events

    def last_seq(self) -> int:
        return int(self.get("/api/events", after=0)["last_seq"])


@pytest.fixture(scope="module")
def server(shared_server: Served) -> Iterator[Server]:
    """The session's shared server (conftest), its trajectory stopped for this module and played again after."""
    health, client = shared_server.health, shared_server.client
    scene = health.get("scene_url") or f"http://127.0.0.1:{health['viser_port']}/"
    srv = Server(shared_server.proc, client, shared_server.base, scene, shared_server.log)
    set_playing(client, False)
    yield srv
    set_playing(client, True)


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with chromium() as b:
        yield b


def open_scene(browser: Browser, server: Server, width: int, height: int, frames: int = SCENE_SETTLE_FRAMES) -> Page:
    """The 3D scene in a fresh context, with the browser's pointer-down times recorded, once its panel is built
    and it has rendered ``frames`` frames (0 for a test of the panel alone: a frame of the scene costs
    software WebGL about half a second of CPU)."""
    context = browser.new_context(viewport={"width": width, "height": height}, accept_downloads=True)
    page = context.new_page()
    page.add_init_script(
        "window.__downs = []; window.addEventListener('pointerdown',"
        " e => window.__downs.push(performance.timeOrigin + e.timeStamp), true);"
    )
    page.goto(server.scene)
    expect(page.locator("canvas").first).to_be_visible(timeout=UI_HANG_MS)
    expect(page.get_by_text("Variant:")).to_be_visible(timeout=UI_HANG_MS)  # the panel is built
    if frames > 0:
        wait_frames(page, frames)
    return page


@pytest.fixture(scope="module")
def scene_page(browser: Browser, server: Server) -> Iterator[Page]:
    """The 3D scene at 1400x900."""
    page = open_scene(browser, server, 1400, 900)
    yield page
    page.context.close()


# -- geometry --------------------------------------------------------------------------------------
def screen_point(
    page: Page, world_m: np.ndarray, camera: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[float, float]:
    """Where a world point appears on the scene's canvas (the initial camera, or camera = (position,
    look_at) [m]; a perspective projection)."""
    box = page.locator("canvas").first.bounding_box()
    assert box is not None
    position, look_at = camera if camera is not None else framing_camera(home_points())
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    v = np.asarray(world_m) - position
    depth = v @ forward
    t = np.tan(0.5 * CAMERA_FOV_RAD)
    aspect = box["width"] / box["height"]
    x_ndc = (v @ right) / (depth * t * aspect)
    y_ndc = (v @ up) / (depth * t)
    return box["x"] + 0.5 * (1 + x_ndc) * box["width"], box["y"] + 0.5 * (1 - y_ndc) * box["height"]


def drag_handle(
    page: Page,
    server: Server,
    arm: str,
    camera: tuple[np.ndarray, np.ndarray] | None = None,
    while_held: Callable[[], float] | None = None,
) -> tuple[float, float]:
    """Press the arm's handle (its +z arrow), move it up; returns (peak |force| [N], pointer-down wall time [s]).
    camera: the scene's initial camera (position, look_at) [m] when it is not the one-rig default;
    while_held: what runs while the handle is held, returning the peak force it saw [N] (default: a
    second of the loop's time, peak_force_within).

    Tries a few points along the arrow (its thin shaft is a few pixels wide in software rendering).
    """
    for frac in (0.55, 0.4, 0.7, 0.3, 0.85):
        tcp = np.array(server.state()["tcp_m"][arm])
        x, y = screen_point(page, tcp + np.array([0.0, 0.0, frac * HANDLE_SCALE_M]), camera)
        page.mouse.move(x, y)
        page.mouse.down()
        force = 0.0
        for step in range(1, 9):
            page.mouse.move(x, y - 6 * step)
            page.wait_for_timeout(40)
        # the scene's script may send the drag with its next frames, which a loaded machine renders seconds
        # apart: the force is read once the page has rendered a few more, not a fixed time after the moves
        wait_frames(page, 3)
        force = while_held() if while_held is not None else peak_force_within(server, arm, 1000, 1.0)
        page.mouse.up()
        down_wall_s = float(page.evaluate("window.__downs[window.__downs.length - 1]")) / 1e3
        if force >= 1.0:
            return force, down_wall_s
    raise AssertionError(f"no drag of the {arm} handle reached the session; see {server.log}")


def peak_force_within(server: Server, arm: str, ticks: int, enough_n: float) -> float:
    """The largest |applied force| [N] on the arm seen within the loop's next ``ticks`` (or until enough_n)."""
    state = server.state()
    end_tick, peak = state["tick"] + ticks, 0.0
    deadline = time.monotonic() + HANG_S
    while state["tick"] < end_tick and peak < enough_n:
        assert time.monotonic() < deadline, "the loop stopped ticking"
        time.sleep(0.02)
        state = server.state()
        peak = max(peak, float(np.linalg.norm(state["applied_n"][arm])))
    return peak


def wait_released(server: Server, arm: str) -> None:
    released = lambda: np.linalg.norm(server.state()["applied_n"][arm]) == 0.0  # noqa: E731
    wait_until(released, f"the {arm} handle's force outlived the release")


# -- the scene -------------------------------------------------------------------------------------
@pytest.mark.parametrize("arm", ARMS)
def test_dragging_each_handle_pushes_that_arm(scene_page: Page, server: Server, arm: str) -> None:
    force, _ = drag_handle(scene_page, server, arm)
    assert force > 1.0
    other = ARMS[1 - ARMS.index(arm)]
    assert np.linalg.norm(server.state()["applied_n"][other]) == 0.0
    wait_released(server, arm)


def test_each_switch_in_the_scene_panel_toggles_the_controller(scene_page: Page, server: Server) -> None:
    for name in ("tau_rec", "tau_biman", "tau_vft"):
        before = server.state()["switches"][name]
        scene_page.get_by_label(name, exact=True).click()
        wait_until(
            lambda: server.state()["switches"][name] != before,  # noqa: B023 (called at once)
            f"clicking {name} in the scene did not change the controller",
        )
        scene_page.get_by_label(name, exact=True).click()  # and back
        wait_until(
            lambda: server.state()["switches"][name] == before,  # noqa: B023 (called at once)
            f"clicking {name} again did not switch it back",
        )
    expect(scene_page.get_by_text("Variant: entire")).to_be_visible(timeout=UI_HANG_MS)


@pytest.mark.parametrize("button", ["Push", "Replay the paper's push"])
def test_scripted_pushes_from_the_scene(scene_page: Page, server: Server, button: str) -> None:
    seq = server.last_seq()
    scene_page.get_by_role("button", name=button, exact=True).click()
    # the loop's time counts from when the loop applied the push (a loaded browser and web side may take
    # seconds to bring the click there)
    pushes = wait_until(
        lambda: [e for e in server.events_after(seq) if e["kind"] == "push"], f"{button}: no push reached the loop"
    )
    assert "20 N peak along (0, 1, 0)" in pushes[-1]["message"]
    peak = peak_force_within(server, "left", 4000, 5.0)  # four seconds of the loop's time
    # polls of the state can miss a short push on a loaded machine; the history samples it in the loop
    history = server.get("/api/history")
    samples = np.asarray(history["applied_n"], dtype=float).reshape(-1, 2)  # (samples, arms): |force| [N]
    if samples.size:
        peak = max(peak, float(samples[:, history["arms"].index("left")].max()))
    assert peak >= 5.0, f"{button}: the push applied no force to the left arm"
    server.client.post("/api/control", json={"action": "reset"})  # end the push (the trajectory stays held)
    wait_released(server, "left")


@pytest.mark.benchmark
def test_drag_to_force_latency(server: Server) -> None:
    """Pointer down on a handle (browser event time) to the loop applying that handle's force (event time).

    In a window of its own, in a browser of its own whose frame rate is not capped (the tests' is):
    software WebGL renders each frame on the CPU, and the page's script (which sends the drag) waits
    for the frame in progress, so the window's size is part of the figure.
    """
    with chromium(frame_hz=None) as browser:
        measure_drag_latency(browser, server)


def measure_drag_latency(browser: Browser, server: Server) -> None:
    page = open_scene(browser, server, LATENCY_VIEWPORT[0], LATENCY_VIEWPORT[1])
    samples = []
    for arm in ARMS:
        for _ in range(LATENCY_SAMPLES_PER_ARM):
            seq = server.last_seq()
            _, down_wall_s = drag_handle(page, server, arm)
            started = f"drag on the {arm} arm"
            starts = [e for e in server.events_after(seq) if e["kind"] == "drag" and e["message"] == started]
            assert starts, "the drag was not reported"
            samples.append(1e3 * (starts[0]["t_wall"] - down_wall_s))
            wait_released(server, arm)
    page.context.close()
    lat = np.array(samples)
    server.latency_ms.extend(samples)
    report = {
        "n": len(lat),
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "min_ms": float(lat.min()),
        "viewport": list(LATENCY_VIEWPORT),
        "load_average_1min": os.getloadavg()[0],
    }
    print("drag-to-force latency:", json.dumps(report))
    (REPO / "out").mkdir(exist_ok=True)
    (REPO / "out" / "drag_latency.json").write_text(json.dumps(report | {"samples_ms": samples}, indent=1))
    assert np.all(lat > 0.0), "a force before its pointer event: the clocks disagree"
    # The target, p99 < 50 ms, is not asserted: with WebGL rendered in software on a shared machine the
    # page's script waits for the frame in progress, which dominates the figure (README). Every drag
    # must still reach the loop within seconds:
    assert report["p99_ms"] < 5000.0, report


# -- the landing page and the docs -----------------------------------------------------------------
def test_downloads_from_the_landing_page(browser: Browser, server: Server, tmp_path: Path) -> None:
    context = browser.new_context(viewport={"width": 1400, "height": 900}, accept_downloads=True)
    page = context.new_page()
    page.goto(f"{server.base}/?scene=0")
    expect(page.locator("#status")).to_have_attribute("data-status", "running", timeout=UI_HANG_MS)
    record = page.locator("#btn-record")
    expect(record).to_be_enabled(timeout=UI_HANG_MS)
    # the button starts or stops by what the page last heard from /api/metrics: wait until it offers a start
    expect(record).to_have_text("start recording", timeout=UI_HANG_MS)
    with page.expect_response("**/api/runs/start"):
        record.click()
    expect(record).to_have_text("stop recording", timeout=UI_HANG_MS)
    page.wait_for_timeout(1200)
    with page.expect_response("**/api/runs/stop"):
        record.click()
    run_id = server.client.get("/api/runs").json()["runs"][0]["run_id"]
    magic = {"CSV": b"t_s,episode,", "MCAP": b"\x89MCAP0\r\n", "figure": b"\x89PNG\r\n\x1a\n"}
    for label, start in magic.items():
        link = page.locator(f"#runs tr:has-text('{run_id}') a", has_text=label)
        expect(link).to_be_visible(timeout=UI_HANG_MS)
        with page.expect_download() as download:
            link.click()
        path = tmp_path / download.value.suggested_filename
        download.value.save_as(path)
        assert path.name.startswith(run_id)
        assert path.read_bytes().startswith(start), label
    context.close()


def test_docs_page_loads_with_no_request_leaving_the_server(browser: Browser, server: Server) -> None:
    context = browser.new_context()
    page = context.new_page()
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    failed: list[str] = []
    page.on("requestfailed", lambda r: failed.append(r.url))
    page.goto(f"{server.base}/docs")
    expect(page.locator(".swagger-ui .info .title")).to_contain_text("bimanual-cmp", timeout=UI_HANG_MS)
    expect(page.locator(".opblock-tag").first).to_be_visible(timeout=UI_HANG_MS)
    outside = [u for u in requests if not (u.startswith(server.base) or u.startswith(("data:", "blob:")))]
    assert outside == [], outside
    assert failed == []
    assert any(u.endswith("/openapi.json") for u in requests)
    page.goto(f"{server.base}/?scene=0")
    expect(page.locator("footer a[href='/openapi.json']")).to_be_visible()
    context.close()
