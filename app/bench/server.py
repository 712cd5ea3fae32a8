"""``python -m app bench --server``: the live server under load, measured from outside.

Starts ``python -m app serve`` on free loopback ports and loads it the way browsers do: every scene
client opens the scene's websocket on the main port (``/scene``, with the page's Origin and viser's
subprotocol), sends a camera message (only then does viser count it as a client and give it its own
drag handles), and one of them drags its left handle back and forth. Meanwhile a steady stream of API
requests runs, and the control loop's own timing is sampled from /api/metrics. Optionally, headless
Chromium pages render the scene on the same machine (``browsers``). Everything is bounded in count and
time, and only 127.0.0.1 is ever contacted.

``abuse=True`` (``bench --server --abuse``) is the issue-17 scenario: ``ABUSE_CLIENTS`` scene clients,
one dragging each arm as hard as a handle pulls (the handle far beyond the spring's clamp), the largest
scripted push (200 N) on the left arm renewed for the whole run, ``ABUSE_EXPORTS`` clients exporting the
run recorded just before (MCAP and figure, again and again: built once, then from the cache), and the
API stream, while the loop records another run. It reports whether the loop
survived (no restart, the tick advancing between every two samples), health in every sample, and the
peak RSS of the web process and of its children (the loop process, the export builds).

:class:`SceneClient` is also what the tests use to send GUI messages over the websocket.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import zstandard

from app.cmp.store import data_dir

MAX_SECONDS = 120.0
MAX_CLIENTS = 16
MAX_RATE_HZ = 500.0
MAX_BROWSERS = 2
ABUSE_CLIENTS = 24
ABUSE_EXPORTS = 4
#: How far an abusing client drags its handle from the TCP [m]: far beyond the handle's force clamp.
ABUSE_DRAG_M = 1.0
#: How often the abuse scenario samples health, the tick and the memory [s].
ABUSE_SAMPLE_S = 1.0
#: The variants ``bench --server --compare N`` runs in its rigs: the first N (repeated beyond five).
BENCH_VARIANTS = ("entire", "biman", "rec", "vft", "none")
#: How far the dragging client moves its handle from the TCP [m] (a 200 N/m spring: up to 10 N).
DRAG_AMPLITUDE_M = 0.05
DRAG_HZ = 0.5
CAMERA_MESSAGE: dict[str, Any] = {
    "type": "ViewerCameraMessage",
    "wxyz": [1.0, 0.0, 0.0, 0.0],
    "position": [1.65, -1.05, 1.0],
    "fov": 1.0,
    "near": 0.01,
    "far": 100.0,
    "image_height": 720,
    "image_width": 1280,
    "look_at": [0.45, 0.12, 0.22],
    "up_direction": [0.0, 0.0, 1.0],
}


def rss_bytes(pid: int | None = None) -> int:
    """The resident memory of a process (default: this one) [bytes], from /proc (Linux); 0 if unknown."""
    try:
        status = Path(f"/proc/{pid or os.getpid()}/status").read_text()
    except OSError:
        return 0
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def decode_window(data: bytes) -> list[dict[str, Any]]:
    """The messages of one viser server->client window (16-byte header, zstd msgpack, binary buffers)."""
    size, compressed = int.from_bytes(data[:8], "little"), int.from_bytes(data[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(data[16 : 16 + compressed], max_output_size=size)
    messages: list[dict[str, Any]] = msgspec.msgpack.decode(inner)["messages"]
    return messages


class SceneClient:
    """A browser-like client of the scene's websocket on the main port.

    Args:
        port: the main port.
        origin: the Origin header (a browser always sends its page's); None sends none.
        token: the server's token, sent as its cookie.
        path: the websocket's path ("" for viser's own port, which tests reach as the proxy does).
        headers: further handshake headers.
    """

    def __init__(
        self,
        port: int,
        origin: str | None = "self",
        token: str | None = None,
        path: str = "/scene",
        headers: dict[str, str] | None = None,
    ) -> None:
        self.port = port
        self.origin = f"http://127.0.0.1:{port}" if origin == "self" else origin
        self.token = token
        self.path = path
        self.headers = dict(headers or {})
        self.ws: Any = None
        self.received = 0
        #: GUI inputs by label: (uuid, the creation message); transform controls by name: owner.
        self.gui: dict[str, tuple[str, dict[str, Any]]] = {}
        self.controls: dict[str, str] = {}
        #: the last default-lights message (its "enabled" and "cast_shadow"), None before one came
        self.lights: dict[str, Any] | None = None

    async def connect(self) -> None:
        """Open the websocket (raises websockets' InvalidStatus when the handshake is refused)."""
        import viser
        from websockets.asyncio.client import connect

        headers = dict(self.headers)
        if self.token:
            headers["Cookie"] = f"bimanual_cmp_token={self.token}"
        self.ws = await connect(
            f"ws://127.0.0.1:{self.port}{self.path}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            origin=self.origin,  # type: ignore[arg-type]
            additional_headers=headers,
            max_size=None,
            compression=None,
            proxy=None,
        )

    async def send(self, message: dict[str, Any]) -> None:
        await self.ws.send(msgspec.msgpack.encode(message))

    async def send_camera(self) -> None:
        """What makes viser count this connection as a client (and give it its handles)."""
        await self.send(CAMERA_MESSAGE)

    async def receive(self, timeout_s: float) -> int:
        """Take messages for up to timeout_s [s], noting GUI inputs, transform controls and the lights;
        returns windows."""
        windows = 0
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            try:
                data = await asyncio.wait_for(self.ws.recv(), timeout=left)
            except asyncio.TimeoutError:
                break
            windows += 1
            self.received += 1
            if isinstance(data, bytes):
                self._note(decode_window(data))
        return windows

    async def wait_for_gui(self, label: str, timeout_s: float = 10.0) -> str:
        """The uuid of the GUI input with this label, once the server has sent it."""
        end = time.monotonic() + timeout_s
        while label not in self.gui and time.monotonic() < end:
            await self.receive(0.2)
        if label not in self.gui:
            raise TimeoutError(f"no GUI input {label!r} within {timeout_s} s")
        return self.gui[label][0]

    async def wait_for_control(self, name: str, timeout_s: float = 10.0) -> str:
        """The owner of the transform control ``name`` (its drag messages must echo it)."""
        end = time.monotonic() + timeout_s
        while name not in self.controls and time.monotonic() < end:
            await self.receive(0.2)
        if name not in self.controls:
            raise TimeoutError(f"no transform control {name!r} within {timeout_s} s")
        return self.controls[name]

    async def set_gui(self, label: str, value: Any) -> None:
        """Send a GUI edit, as viser's client does when a user changes an input."""
        await self.send({"type": "GuiUpdateMessage", "uuid": self.gui[label][0], "updates": {"value": value}})

    async def drag(self, name: str, position: tuple[float, float, float], phase: str = "update") -> None:
        """Send a drag of a transform control: phase "start", "update" or "end"."""
        owner = self.controls.get(name, "")
        if phase == "start":
            await self.send({"type": "TransformControlsDragStartMessage", "name": name, "owner": owner})
        elif phase == "end":
            await self.send({"type": "TransformControlsDragEndMessage", "name": name, "owner": owner})
        else:
            message = {"name": name, "wxyz": [1.0, 0.0, 0.0, 0.0], "position": list(position), "owner": owner}
            await self.send({"type": "TransformControlsUpdateMessage", **message})

    async def close(self) -> None:
        """The closing handshake, reading (and dropping) what the server still sends meanwhile: a client
        that has stopped reading has a full incoming queue, behind which the server's close frame waits, and
        websockets then gives up only after its close_timeout (10 s; python-websockets issue 1555)."""
        if self.ws is None:
            return
        import websockets

        async def drain() -> None:
            with contextlib.suppress(websockets.ConnectionClosed):
                async for _ in self.ws:
                    pass

        reader = asyncio.create_task(drain())
        try:
            await self.ws.close()
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reader

    def _note(self, messages: list[dict[str, Any]]) -> None:
        for m in messages:
            kind = m.get("type", "")
            if kind.startswith("Gui") and "uuid" in m and isinstance(m.get("props"), dict) and "label" in m["props"]:
                self.gui[str(m["props"]["label"])] = (str(m["uuid"]), m)
            elif kind == "TransformControlsMessage" and "name" in m:
                self.controls[str(m["name"])] = str(m.get("owner", ""))
            elif kind == "EnableLightsMessage":
                self.lights = m


async def _scene_client(
    port: int,
    seconds: float,
    counts: list[int],
    drags: bool,
    tcp_m: list[float],
    arm: str = "left",
    amplitude_m: float = DRAG_AMPLITUDE_M,
) -> None:
    client = SceneClient(port)
    await client.connect()
    handle = f"/{arm}/handle"
    try:
        await client.send_camera()
        if drags:
            await client.wait_for_control(handle)
            await client.drag(handle, (0.0, 0.0, 0.0), "start")
        start = time.monotonic()
        end = start + seconds
        while (now := time.monotonic()) < end:
            if drags:
                offset = amplitude_m * math.sin(2.0 * math.pi * DRAG_HZ * (now - start))
                position = (tcp_m[0], tcp_m[1] + offset, tcp_m[2])
                await client.drag(handle, position)
            counts[0] += await client.receive(min(0.05, end - now))
        if drags:
            await client.drag(handle, (0.0, 0.0, 0.0), "end")
    finally:
        await client.close()


API_REQUESTS: list[tuple[str, str, dict[str, Any] | None]] = [
    ("GET", "/api/metrics", None),
    ("GET", "/api/state", None),
    ("POST", "/api/switches", {"tau_rec": True, "tau_biman": True, "tau_vft": True}),
    ("GET", "/api/history", None),
    ("POST", "/api/push", {"arm": "right", "direction": [0, 1, 0], "peak_n": 5.0, "duration_s": 0.5}),
]
#: The abuse scenario's stream: the scripted push is the 200 N one (one push at a time), not these.
ABUSE_API_REQUESTS = [r for r in API_REQUESTS if r[1] != "/api/push"] + [
    ("GET", "/api/health", None),
    ("GET", "/api/runs", None),
]


async def _api_stream(
    base: str,
    rate_hz: float,
    seconds: float,
    latencies: list[float],
    errors: list[str],
    requests: list[tuple[str, str, dict[str, Any] | None]] = API_REQUESTS,
) -> None:
    import httpx

    n = int(rate_hz * seconds)
    async with httpx.AsyncClient(base_url=base, timeout=5.0, trust_env=False) as client:
        start = time.monotonic()
        for i in range(n):
            due = start + i / rate_hz
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            method, path, body = requests[i % len(requests)]
            t0 = time.perf_counter()
            try:
                r = await client.request(method, path, json=body)
                if r.status_code >= 400:
                    errors.append(f"{method} {path}: {r.status_code}")
            except httpx.HTTPError as exc:
                errors.append(f"{method} {path}: {exc}")
            latencies.append(time.perf_counter() - t0)


async def _sample_loop(base: str, seconds: float, samples: list[dict[str, Any]]) -> None:
    import httpx

    async with httpx.AsyncClient(base_url=base, timeout=5.0, trust_env=False) as client:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            await asyncio.sleep(2.0)
            metrics = await client.get("/api/metrics")
            health = await client.get("/api/health")
            if metrics.status_code == 200:
                samples.append(
                    {"wall": time.monotonic(), "clients": health.json()["scene_clients"], **metrics.json()["loop"]}
                )


def _rss_tree(pid: int) -> tuple[int, int]:
    """(RSS of the process, summed RSS of its children) [bytes], from /proc (0 when unknown)."""
    children = 0
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            for child in (task / "children").read_text().split():
                children += rss_bytes(int(child))
    except OSError:
        pass
    return rss_bytes(pid), children


async def _abuse_push(base: str, seconds: float, errors: list[str]) -> None:
    """The largest scripted push on the left arm (the dragged one too), renewed as each one ends."""
    import httpx

    from app.sim import MAX_PUSH_N

    duration_s = 5.0
    body = {"arm": "left", "direction": [0, 1, 0], "peak_n": MAX_PUSH_N, "duration_s": duration_s}
    async with httpx.AsyncClient(base_url=base, timeout=10.0, trust_env=False) as client:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                r = await client.post("/api/push", json=body)
                if r.status_code != 200:
                    errors.append(f"push: {r.status_code}")
            except httpx.HTTPError as exc:
                errors.append(f"push: {type(exc).__name__}")
            await asyncio.sleep(min(duration_s, max(0.0, end - time.monotonic())))


async def _abuse_exports(base: str, seconds: float, run_id: str, k: int, codes: list[int]) -> None:
    """One client exporting a run, again and again (MCAP and figure in turn)."""
    import httpx

    kinds = ("mcap", "figure.png")
    async with httpx.AsyncClient(base_url=base, timeout=seconds + 60.0, trust_env=False) as client:
        end = time.monotonic() + seconds
        i = k
        while time.monotonic() < end:
            try:
                r = await client.get(f"/api/runs/{run_id}/{kinds[i % 2]}")
                codes.append(r.status_code)
                if r.status_code == 429:
                    await asyncio.sleep(float(r.headers.get("retry-after", "1")))
            except httpx.HTTPError:
                codes.append(0)
            i += 1


async def _abuse_sample(base: str, pid: int, seconds: float, samples: list[dict[str, Any]]) -> None:
    import httpx

    async with httpx.AsyncClient(base_url=base, timeout=10.0, trust_env=False) as client:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            await asyncio.sleep(ABUSE_SAMPLE_S)
            web, children = _rss_tree(pid)
            sample: dict[str, Any] = {"wall": time.monotonic(), "web_rss": web, "children_rss": children}
            try:
                health = (await client.get("/api/health")).json()
                metrics = await client.get("/api/metrics")
                sample.update(ready=bool(health["ready"]), restarts=int(health["loop_restarts"]))
                sample.update(clients=health["scene_clients"])
                if metrics.status_code == 200:
                    sample.update(metrics.json()["loop"])
            except (httpx.HTTPError, ValueError, KeyError):
                sample.update(ready=False)
            samples.append(sample)


async def _when_ready(client: Any, method: str, path: str, body: Any = None, timeout_s: float = 60.0) -> Any:
    """A request repeated while it answers 503 (a busy machine stalls the loop for moments); its JSON."""
    deadline = time.monotonic() + timeout_s
    while True:
        r = await client.request(method, path, json=body)
        if r.status_code != 503 or time.monotonic() > deadline:
            r.raise_for_status()
            return r.json()
        await asyncio.sleep(0.2)


async def _measure_abuse(port: int, pid: int, rate_hz: float, seconds: float) -> dict[str, Any]:
    import httpx

    base = f"http://127.0.0.1:{port}"
    async with httpx.AsyncClient(base_url=base, timeout=10.0, trust_env=False) as client:
        tcp = (await _when_ready(client, "GET", "/api/state"))["tcp_m"]
        started = await _when_ready(client, "POST", "/api/runs/start", {"decimation": 1, "note": "bench --abuse"})
        run_id = started["run_id"]
        await asyncio.sleep(10.0)  # a run of 10k rows to export (a recording one is not exported)
        await _when_ready(client, "POST", "/api/runs/stop", {"run_id": run_id})
        # the loop records during the scenario too
        recording = await _when_ready(client, "POST", "/api/runs/start", {"decimation": 1, "note": "during"})
    web0, children0 = _rss_tree(pid)
    counts = [[0] for _ in range(ABUSE_CLIENTS)]
    latencies: list[float] = []
    errors: list[str] = []
    push_errors: list[str] = []
    export_codes: list[int] = []
    samples: list[dict[str, Any]] = []
    arms = ("left", "right")
    await asyncio.gather(
        *(
            _scene_client(port, seconds, c, i < 2, tcp[arms[i % 2]], arms[i % 2], ABUSE_DRAG_M)
            for i, c in enumerate(counts)
        ),
        _abuse_push(base, seconds, push_errors),
        *(_abuse_exports(base, seconds, run_id, k, export_codes) for k in range(ABUSE_EXPORTS)),
        _api_stream(base, rate_hz, seconds, latencies, errors, ABUSE_API_REQUESTS),
        _abuse_sample(base, pid, seconds, samples),
    )
    final_stop = "stopped"
    async with httpx.AsyncClient(base_url=base, timeout=30.0, trust_env=False) as client:
        try:
            await _when_ready(client, "POST", "/api/runs/stop", {"run_id": recording["run_id"]}, timeout_s=20.0)
        except httpx.HTTPError as exc:  # a loop that is down cannot stop it: reported, the figures still are
            final_stop = f"not stopped: {exc}"[:200]
    timed = [s for s in samples if "ticks" in s]
    if len(timed) < 2:
        raise RuntimeError("the server did not report its loop timing")
    ticks = [s["ticks"] for s in timed]
    rate = (ticks[-1] - ticks[0]) / (timed[-1]["wall"] - timed[0]["wall"])
    lat = np.array(latencies) * 1e3
    return {
        "abuse": True,
        "clients": ABUSE_CLIENTS,
        "scene_clients_counted": int(max(s.get("clients", 0) for s in samples)),
        "seconds": seconds,
        "api_rate_hz": rate_hz,
        "rate_hz": float(rate),
        "lag_p50_ms": float(np.median([s["lag_p50_ms"] for s in timed])),
        "lag_p99_ms": float(max(s["lag_p99_ms"] for s in timed)),
        "tick_p50_us": float(np.median([s["tick_p50_us"] for s in timed])),
        "tick_cpu_p50_us": float(np.median([s["tick_cpu_p50_us"] for s in timed])),
        "overruns": float(timed[-1]["overruns"] - timed[0]["overruns"]),
        "samples": len(samples),
        "health_true_samples": sum(bool(s.get("ready")) for s in samples),
        "tick_advanced_every_sample": all(b > a for a, b in itertools.pairwise(ticks)),
        "loop_restarts": max(int(s.get("restarts", 0)) for s in samples),
        "loop_survived": all(bool(s.get("ready")) for s in samples)
        and max(int(s.get("restarts", 0)) for s in samples) == 0,
        "web_rss_start_mb": web0 / 2**20,
        "web_rss_peak_mb": max(s["web_rss"] for s in samples) / 2**20,
        "children_rss_start_mb": children0 / 2**20,
        "children_rss_peak_mb": max(s["children_rss"] for s in samples) / 2**20,
        "exports": {str(code): export_codes.count(code) for code in sorted(set(export_codes))},
        "push_errors": len(push_errors),
        "api_requests": len(latencies),
        "api_errors": len(errors),
        "api_error_examples": sorted(set(errors))[:3],
        "api_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
        "api_p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
        "final_stop": final_stop,
        "load_average": list(os.getloadavg()),
    }


async def _browsers(port: int, n: int, seconds: float) -> None:
    """n headless Chromium pages rendering the scene (software WebGL) for the whole measurement."""
    if n == 0:
        return
    from playwright.async_api import async_playwright

    args = ["--no-sandbox", "--disable-gpu", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"]
    async with async_playwright() as p:
        browser = await p.chromium.launch(executable_path="/usr/bin/chromium", args=args)
        try:
            pages = [await browser.new_page(viewport={"width": 1280, "height": 720}) for _ in range(n)]
            for page in pages:
                await page.goto(f"http://127.0.0.1:{port}/scene/")
            await asyncio.sleep(seconds)
        finally:
            await browser.close()


async def _measure(port: int, clients: int, rate_hz: float, seconds: float, browsers: int) -> dict[str, Any]:
    import httpx

    base = f"http://127.0.0.1:{port}"
    async with httpx.AsyncClient(base_url=base, timeout=5.0, trust_env=False) as client:
        tcp = (await client.get("/api/state")).json()["tcp_m"]["left"]
    counts = [[0] for _ in range(clients)]
    latencies: list[float] = []
    errors: list[str] = []
    samples: list[dict[str, Any]] = []
    await asyncio.gather(
        *(_scene_client(port, seconds, c, i == 0, tcp) for i, c in enumerate(counts)),
        _api_stream(base, rate_hz, seconds, latencies, errors),
        _sample_loop(base, seconds, samples),
        _browsers(port, browsers, seconds),
    )
    if len(samples) < 2:
        raise RuntimeError("the server did not report its loop timing")
    rate = (samples[-1]["ticks"] - samples[0]["ticks"]) / (samples[-1]["wall"] - samples[0]["wall"])
    lat = np.array(latencies) * 1e3
    return {
        "clients": clients,
        "browsers": browsers,
        "scene_clients_counted": int(max(s["clients"] for s in samples)),
        "api_rate_hz": rate_hz,
        "seconds": seconds,
        "control_rate_hz": float(rate),
        "lag_p50_ms": float(np.median([s["lag_p50_ms"] for s in samples])),
        "lag_p99_ms": float(max(s["lag_p99_ms"] for s in samples)),
        "tick_p50_us": float(np.median([s["tick_p50_us"] for s in samples])),
        "tick_cpu_p50_us": float(np.median([s["tick_cpu_p50_us"] for s in samples])),
        "overruns": float(samples[-1]["overruns"] - samples[0]["overruns"]),
        "scene_msgs_per_s_per_client": float(np.mean([c[0] for c in counts]) / seconds),
        "api_requests": len(latencies),
        "api_errors": len(errors),
        "api_error_examples": sorted(set(errors))[:3],
        "api_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
        "api_p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
    }


def bench_variants(n: int) -> tuple[str, ...]:
    """The variants of ``bench --server --compare n``'s rigs, the main one first."""
    return tuple(BENCH_VARIANTS[i % len(BENCH_VARIANTS)] for i in range(n))


def run_server_bench(
    clients: int = 4,
    rate_hz: float = 50.0,
    seconds: float = 20.0,
    data: str | None = None,
    browsers: int = 0,
    abuse: bool = False,
    compare: int = 1,
) -> dict[str, Any]:
    """Start a server, load it, measure, stop it. Bounded: clients, rate, browsers and time are capped.

    ``abuse``: the issue-17 scenario instead of the plain load (see the module docstring); clients and
    browsers are then its own. ``compare``: rigs in the loop (``serve --compare``, bench_variants; 1: one
    rig). Either way the result has the offline ``tick_us`` (app.bench.tick, the same run, after the
    server stopped) beside the live loop's figures; ``live_tick_us_per_rig`` is the loop's own cost, its
    median tick's CPU time in the loop's thread, divided by the rigs (``live_tick_wall_us_per_rig``: the same
    from the wall clock, which counts the waits for the interpreter and the processor that other threads and
    processes cause), ``live_to_paced_tick`` compares it with the offline tick paced at 1 kHz as the loop is
    (app.bench.tick.paced_tick_us), and ``load_avg_1m`` says how busy the machine was.
    """
    if not (
        1 <= clients <= MAX_CLIENTS
        and 0.0 < rate_hz <= MAX_RATE_HZ
        and 5.0 <= seconds <= MAX_SECONDS
        and 0 <= browsers <= MAX_BROWSERS
    ):
        raise ValueError(
            f"clients 1-{MAX_CLIENTS}, rate (0, {MAX_RATE_HZ:g}] Hz, seconds 5-{MAX_SECONDS:g}, "
            f"browsers 0-{MAX_BROWSERS}"
        )
    if compare < 1:
        raise ValueError("compare takes 1 rig or more (serve --compare refuses more than it runs)")
    variants = bench_variants(compare)
    extra = ["--compare", ",".join(variants)] if compare > 1 else []
    port, viser_port = free_port(), free_port()
    folder = str(data_dir(data))  # the one rule of every command: --data, $BIMANUAL_CMP_DATA or <repo>/data
    log = tempfile.TemporaryFile()  # noqa: SIM115 (closed in the finally below, after the server)
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "app", "serve", "--port", str(port), "--viser-port", str(viser_port)),
            *("--data", folder, *extra),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        import httpx

        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            with contextlib.suppress(httpx.HTTPError, ValueError):
                health = httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=2.0, trust_env=False).json()
                if health.get("ready"):
                    break
            if proc.poll() is not None:
                raise RuntimeError("the server exited while starting")
            time.sleep(0.5)
        else:
            raise RuntimeError("the server did not start within 120 s")
        time.sleep(2.0)  # let the loop settle
        if abuse:
            result = asyncio.run(_measure_abuse(port, proc.pid, rate_hz, seconds))
        else:
            result = asyncio.run(_measure(port, clients, rate_hz, seconds, browsers))
        load_avg = os.getloadavg()[0]
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
    from app.bench.tick import run_bench

    offline = run_bench(ticks=2000, folder=folder)
    per_rig = result["tick_cpu_p50_us"] / compare  # the loop's own cost: its thread's CPU time
    result.setdefault("rate_hz", result.get("control_rate_hz"))
    return {"tick_us": offline["tick_us"], **result} | {
        "rigs": compare,
        "variants": list(variants),
        "live_tick_us_per_rig": per_rig,
        "live_tick_wall_us_per_rig": result["tick_p50_us"] / compare,
        "live_to_offline_tick": per_rig / offline["tick_us"],
        "paced_tick_us": offline["paced_tick_us"],
        "live_to_paced_tick": per_rig / offline["paced_tick_us"],
        "load_avg_1m": load_avg,
    }
