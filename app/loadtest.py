"""``python -m app bench --server``: the live server under load, measured from outside.

Starts ``python -m app serve`` on free loopback ports, connects several viser websocket clients (as
browsers do, with viser's subprotocol) and sends a steady stream of API requests, all bounded in count
and time; meanwhile it samples the control loop's own timing from /api/metrics. Reports the control
rate, the loop's wall-clock lag (p50/p99), the scene update rate each client receives, and the API
latency (p50/p99). Only 127.0.0.1 is ever contacted.
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

MAX_SECONDS = 120.0
MAX_CLIENTS = 16
MAX_RATE_HZ = 500.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _scene_client(port: int, seconds: float, counts: list[int]) -> None:
    import viser
    import websockets

    uri = f"ws://127.0.0.1:{port}"
    async with websockets.connect(uri, subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:  # type: ignore[list-item]
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                await asyncio.wait_for(ws.recv(), timeout=left)
            except asyncio.TimeoutError:
                break
            counts[0] += 1


async def _api_stream(base: str, rate_hz: float, seconds: float, latencies: list[float], errors: list[str]) -> None:
    import httpx

    requests = [
        ("GET", "/api/metrics", None),
        ("GET", "/api/state", None),
        ("POST", "/api/switches", {"tau_rec": True, "tau_biman": True, "tau_vft": True}),
        ("GET", "/api/history", None),
        ("POST", "/api/push", {"arm": "left", "direction": [0, 1, 0], "peak_n": 5.0, "duration_s": 0.5}),
    ]
    n = int(rate_hz * seconds)
    async with httpx.AsyncClient(base_url=base, timeout=5.0) as client:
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


async def _sample_loop(base: str, seconds: float, samples: list[dict[str, float]]) -> None:
    import httpx

    async with httpx.AsyncClient(base_url=base, timeout=5.0) as client:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            await asyncio.sleep(2.0)
            r = await client.get("/api/metrics")
            if r.status_code == 200:
                samples.append({"wall": time.monotonic(), **r.json()["loop"]})


async def _measure(port: int, viser_port: int, clients: int, rate_hz: float, seconds: float) -> dict[str, Any]:
    base = f"http://127.0.0.1:{port}"
    counts = [[0] for _ in range(clients)]
    latencies: list[float] = []
    errors: list[str] = []
    samples: list[dict[str, float]] = []
    await asyncio.gather(
        *(_scene_client(viser_port, seconds, c) for c in counts),
        _api_stream(base, rate_hz, seconds, latencies, errors),
        _sample_loop(base, seconds, samples),
    )
    if len(samples) < 2:
        raise RuntimeError("the server did not report its loop timing")
    rate = (samples[-1]["ticks"] - samples[0]["ticks"]) / (samples[-1]["wall"] - samples[0]["wall"])
    lat = np.array(latencies) * 1e3
    return {
        "clients": clients,
        "api_rate_hz": rate_hz,
        "seconds": seconds,
        "control_rate_hz": float(rate),
        "lag_p50_ms": float(np.median([s["lag_p50_ms"] for s in samples])),
        "lag_p99_ms": float(max(s["lag_p99_ms"] for s in samples)),
        "tick_p50_us": float(np.median([s["tick_p50_us"] for s in samples])),
        "overruns": float(samples[-1]["overruns"] - samples[0]["overruns"]),
        "scene_msgs_per_s_per_client": float(np.mean([c[0] for c in counts]) / seconds),
        "api_requests": len(latencies),
        "api_errors": len(errors),
        "api_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
        "api_p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
    }


def run_server_bench(
    clients: int = 4, rate_hz: float = 50.0, seconds: float = 20.0, data: str | None = None
) -> dict[str, Any]:
    """Start a server, load it, measure, stop it. Bounded: clients, rate and time are capped."""
    if not (1 <= clients <= MAX_CLIENTS and 0.0 < rate_hz <= MAX_RATE_HZ and 5.0 <= seconds <= MAX_SECONDS):
        raise ValueError(f"clients 1-{MAX_CLIENTS}, rate (0, {MAX_RATE_HZ:g}] Hz, seconds 5-{MAX_SECONDS:g}")
    port, viser_port = free_port(), free_port()
    folder = data or os.environ.get("BIMANUAL_CMP_DATA") or str(Path(__file__).resolve().parent.parent / "data")
    log = tempfile.TemporaryFile()  # noqa: SIM115 (closed in the finally below, after the server)
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "serve", "--port", str(port), "--viser-port", str(viser_port), "--data", folder],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        import httpx

        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=2.0).json().get("status") == "running":
                    break
            except (httpx.HTTPError, ValueError):
                pass
            if proc.poll() is not None:
                raise RuntimeError("the server exited while starting")
            time.sleep(0.5)
        else:
            raise RuntimeError("the server did not start within 120 s")
        time.sleep(2.0)  # let the loop settle
        return asyncio.run(_measure(port, viser_port, clients, rate_hz, seconds))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
