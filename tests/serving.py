"""Helpers for the tests that run ``python -m app serve`` in a subprocess, drive it with Chromium, and wait.

Waiting: a test waits for a condition (wait_until) or for the loop to advance a number of its own
ticks (wait_ticks; api_tick reads a server's counter), never for a wall-clock interval. HANG_S, the
wall-clock ceiling of every wait, is generous on purpose: it only turns a hang into a failure.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import httpx

from app.bench.server import free_port

if TYPE_CHECKING:
    from playwright.sync_api import Browser

REPO = Path(__file__).resolve().parent.parent
#: The wall-clock ceiling of a wait [s]: far beyond any wait of a working loop on a loaded machine.
HANG_S = 300.0
#: The same ceiling for a browser's waits [ms]: software WebGL on a loaded 2-core machine can take a
#: minute to build the scene, which a page's own 30 s default would call a failure.
UI_HANG_MS = round(HANG_S * 1000)
T = TypeVar("T")


def wait_until(condition: Callable[[], T], what: str, ceiling_s: float = HANG_S, poll_s: float = 0.01) -> T:
    """Poll condition() until it is truthy and return it; AssertionError(what) after ceiling_s (a hang)."""
    deadline = time.monotonic() + ceiling_s
    while True:
        value = condition()
        if value:
            return value
        assert time.monotonic() < deadline, f"{what} (nothing after {ceiling_s:.0f} s: hung?)"
        time.sleep(poll_s)


def came_true(predicate: Callable[[], object], timeout_s: float = HANG_S) -> bool:
    """Whether predicate() came true within timeout_s [s] of wall time, polled every 20 ms (for ``assert
    came_true(...)``; wait_until asserts itself and returns the value)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def wait_for_value(read: Callable[[], T], accept: Callable[[T], bool], what: str, ceiling_s: float = HANG_S) -> T:
    """Poll read() until accept(value) holds and return that value (see wait_until)."""
    seen: list[T] = []

    def accepted() -> bool:
        seen[:] = [read()]
        return accept(seen[0])

    wait_until(accepted, what, ceiling_s)
    return seen[0]


def wait_ticks(read_tick: Callable[[], int], n: int, ceiling_s: float = HANG_S) -> int:
    """Wait until the loop's tick counter (read_tick()) advanced by n ticks from now; the tick reached.

    A negative reading means "not known now" (see api_tick) and is skipped.
    """
    start = wait_for_value(read_tick, lambda tick: tick >= 0, "the loop's tick counter is not readable", ceiling_s)
    reached: list[int] = []

    def advanced() -> bool:
        reached[:] = [read_tick()]
        return reached[0] >= start + n

    wait_until(advanced, f"the loop did not advance {n} ticks from tick {start}", ceiling_s)
    return reached[0]


def api_tick(client: httpx.Client) -> int:
    """A server's loop tick counter (/api/state ``tick``); -1 while the loop is not ready (503: on a
    loaded machine the loop process may miss the CPU for seconds), so that a wait goes on."""
    r = client.get("/api/state")
    if r.status_code == 503:
        return -1
    assert r.status_code == 200, r.text
    return int(r.json()["tick"])


def ready_request(client: httpx.Client, method: str, path: str, **kwargs: Any) -> httpx.Response:
    """A request, repeated while the server answers 503 because its loop is briefly not ready (HANG_S at most)."""
    responses: list[httpx.Response] = []

    def answered() -> bool:
        responses[:] = [client.request(method, path, **kwargs)]
        return responses[0].status_code != 503

    wait_until(answered, f"{method} {path}: the loop stayed not ready", poll_s=0.1)
    return responses[0]


def set_playing(client: httpx.Client, playing: bool) -> None:
    """Play or stop the trajectory and wait until the loop has done it: a loop that is behind answers 202
    (queued, applied when it catches up), whose ``playing`` is still the old one."""
    action = "play" if playing else "stop"
    r = client.post("/api/control", json={"action": action})
    assert r.status_code in (200, 202), r.text
    if r.status_code == 200:
        assert r.json()["playing"] is playing, r.text
    wait_until(
        lambda: ready_request(client, "GET", "/api/state").json()["playing"] is playing,
        f"the loop did not apply {action!r}",
        poll_s=0.05,
    )


#: Debian's Chromium, driven by Playwright (no browser download), with software WebGL.
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--use-gl=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def serve_command(port: int, viser_port: int, data: Path, extra: Sequence[str] = ()) -> list[str]:
    """The command line of a demo server on the given ports and data folder (and further flags), its
    scene lit without shadows (--no-shadows): the tests' Chromium renders WebGL in software, where the
    shadows cost a frame three times the CPU, which the server under test and the other worker need."""
    ports = ["--port", str(port), "--viser-port", str(viser_port)]
    return [sys.executable, "-m", "app", "serve", *ports, "--data", str(data), "--no-shadows", *extra]


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    """Stop a server the way a user does (Ctrl-C), and kill it if it does not end within 20 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class LoopReadyTransport(httpx.HTTPTransport):
    """Repeats a request the server refused with 503 because its loop is not ready at that moment.

    On a loaded machine the loop process may miss the CPU for longer than health's stall limit; the API
    then refuses every session request (before acting on it) with 503 and the loop's state as the
    reason, which says nothing about the request. A 503 that follows an action (the loop did not
    acknowledge in time) is not repeated. HANG_S at most.
    """

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        deadline = time.monotonic() + HANG_S
        while True:
            response = super().handle_request(request)
            if response.status_code != 503 or time.monotonic() > deadline:
                return response
            response.read()
            if "control loop" not in response.text or "acknowledge" in response.text:
                return response
            response.close()
            time.sleep(0.1)


def loop_ready_client(base_url: str) -> httpx.Client:
    """A client of a server whose session requests wait out a briefly stalled loop (LoopReadyTransport)."""
    return httpx.Client(base_url=base_url, timeout=60.0, transport=LoopReadyTransport())  # 60 s: a loaded machine


@dataclass
class Served:
    """A running ``serve`` subprocess: its process, a client, its ports, data folder, log and first health."""

    proc: subprocess.Popen[bytes]
    client: httpx.Client
    port: int
    viser_port: int
    data: Path
    log: Path
    health: dict[str, Any]

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")

    def tick(self) -> int:
        return api_tick(self.client)


@contextmanager
def ready_server(
    data: Path, log: Path, timeout_s: float = HANG_S, poll_s: float = 0.1, extra: Sequence[str] = ()
) -> Iterator[Served]:
    """A ``serve`` subprocess on free ports, once /api/health says ready (a Served); extra: further
    flags of ``serve`` (e.g. ``--compare``).

    Its output goes to ``log``; the server is stopped (stop_server) when the block ends. Its client
    waits out a briefly stalled loop (loop_ready_client); use a plain httpx.Client to see every 503.
    """
    port, viser_port = free_port(), free_port()
    with log.open("wb") as out:
        proc = subprocess.Popen(
            serve_command(port, viser_port, data, extra),
            cwd=REPO,
            stdout=out,
            stderr=out,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    client = loop_ready_client(f"http://127.0.0.1:{port}")
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            assert proc.poll() is None, log.read_text(errors="replace")
            assert time.monotonic() < deadline, f"the server did not become ready:\n{log.read_text(errors='replace')}"
            try:
                health: dict[str, Any] = client.get("/api/health").json()
            except httpx.TransportError:
                time.sleep(poll_s)
                continue
            if health["ready"]:
                break
            time.sleep(poll_s)
        yield Served(proc, client, port, viser_port, data, log, health)
    finally:
        client.close()
        stop_server(proc)


#: The frame rate every test page is held to [Hz], and the device pixel ratio it renders at. Software
#: WebGL renders a frame of the scene (without shadows: serve_command) in about 220 ms of CPU at a
#: ratio of 1 and about 110 ms at 0.5, and the scene asks for frames while anything moves, so an
#: uncapped page keeps a core busy that the server under test needs: at 5 Hz and 0.5 a scene page
#: takes about a third of a core. Layout, clicks and coordinates are in CSS pixels, which the ratio
#: leaves alone; screenshots come out at half the viewport's size. Nothing waits on a frame except
#: Playwright's "stable" checks (two frames) and wait_frames.
TEST_FRAME_HZ = 5.0
TEST_DEVICE_SCALE = 0.5
FRAME_CAP_SCRIPT = """(() => {
  const request = window.requestAnimationFrame.bind(window);
  const period = 1000 / %s;
  let last = -Infinity;
  window.requestAnimationFrame = (callback) => request(function wait(now) {
    if (now - last >= period - 1) { last = now; callback(now); } else { request(wait); }
  });
})();"""


#: How many frames a freshly opened scene renders before a test points at it: its nodes (the robot and
#: this client's handles, which come after the panel) are in three.js's scene graph, placed by a render, so
#: a click's ray meets them. Counted in the browser's own frames, so a loaded machine that renders slowly
#: waits longer, and an idle one does not sit out a fixed sleep.
SCENE_SETTLE_FRAMES = 10
WAIT_FRAMES_SCRIPT = """(n) => new Promise((resolve) => {
  let left = n;
  const frame = () => (--left <= 0 ? resolve(true) : requestAnimationFrame(frame));
  requestAnimationFrame(frame);
})"""


def wait_frames(page: Any, n: int = SCENE_SETTLE_FRAMES) -> None:
    """Return once the page has rendered n more animation frames (held to TEST_FRAME_HZ by chromium())."""
    page.evaluate(WAIT_FRAMES_SCRIPT, n)


#: How long a screenshot (a picture to look at, which no test asserts on) may take [ms]. Chromium
#: rendering the scene in software on a loaded machine has taken longer than UI_HANG_MS for one.
SCREENSHOT_MS = 60_000


def save_screenshot(target: Any, path: Path, **kwargs: Any) -> bool:
    """Save a page's or a locator's screenshot to look at; a slow one is skipped (False), with a note."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        target.screenshot(path=str(path), timeout=SCREENSHOT_MS, **kwargs)
    except PlaywrightTimeout:
        print(f"screenshot {path.name} skipped: Chromium did not render it within {SCREENSHOT_MS / 1000:.0f} s")
        return False
    print(f"screenshot: {path}")
    return True


@contextmanager
def chromium(frame_hz: float | None = TEST_FRAME_HZ) -> Iterator[Browser]:
    """A headless Chromium for Playwright (the tests that use it skip when it is missing), its pages
    held to frame_hz frames a second (None: as many as it can render, for a measurement) and rendered at
    TEST_DEVICE_SCALE pixels per CSS pixel (a context or page given its own device_scale_factor keeps it)."""
    from playwright.sync_api import expect, sync_playwright

    cap = None if frame_hz is None else FRAME_CAP_SCRIPT % frame_hz

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        new_context = browser.new_context

        def hang_only_context(**kwargs: Any) -> Any:
            """A context whose actions and waits time out only on a hang (UI_HANG_MS), not on a slow machine."""
            kwargs.setdefault("device_scale_factor", TEST_DEVICE_SCALE)
            context = new_context(**kwargs)
            context.set_default_timeout(UI_HANG_MS)
            if cap is not None:
                context.add_init_script(cap)
            return context

        def hang_only_page(**kwargs: Any) -> Any:
            kwargs.setdefault("device_scale_factor", TEST_DEVICE_SCALE)
            page = new_page(**kwargs)
            page.set_default_timeout(UI_HANG_MS)
            if cap is not None:
                page.add_init_script(cap)
            return page

        new_page = browser.new_page
        browser.new_context = hang_only_context  # type: ignore[method-assign]
        browser.new_page = hang_only_page  # type: ignore[method-assign]
        expect.set_options(timeout=UI_HANG_MS)  # expect()'s own default is 5 s
        yield browser
        browser.close()
