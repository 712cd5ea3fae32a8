"""The attacks of issue 17 on the main port and the internal scene port, reproduced the way they were found.

- viser's share tunnel: ``ShareUrlRequest`` sent straight to the internal port (with a foreign Origin,
  in the very packet that opens the socket) and by a proxied scene client. viser's share client is
  replaced by a recorder: nothing may be attempted. A bare viser server shows the recorder does see it.

The servers here run in this process (the scene while the CMP is "still learning", which needs no
loop), so viser's share client can be patched.
"""

from __future__ import annotations

import asyncio
import base64
import os
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import msgspec
import pytest
import viser
import viser._viser
import websockets
from inprocess import served_app
from serving import came_true

from app.bench.server import SceneClient, free_port
from app.server.runlog import RunStore
from app.server.scene import SceneServer
from app.server.state import ServerState

SHARE_REQUEST = msgspec.msgpack.encode({"type": "ShareUrlRequest"})
FOREIGN_ORIGIN = "http://evil.example"


@pytest.fixture()
def share_calls(monkeypatch: pytest.MonkeyPatch) -> list[tuple[Any, ...]]:
    """Every attempt of viser to open its share tunnel (the tunnel class replaced by a recorder)."""
    calls: list[tuple[Any, ...]] = []

    class RecordingTunnel:
        def __init__(self, *args: Any) -> None:
            calls.append(args)

        def on_disconnect(self, callback: Any) -> None: ...

        def on_connect(self, callback: Any) -> None: ...

        def get_url(self) -> None:
            return None

        def get_status(self) -> str:
            return "failed"

        def close(self) -> None: ...

    monkeypatch.setattr(viser._viser, "ViserTunnel", RecordingTunnel)
    return calls


@dataclass
class InProcess:
    state: ServerState
    scene: SceneServer
    port: int


@pytest.fixture()
def in_process(tmp_path: Path) -> Iterator[InProcess]:
    """The scene (still learning: no loop) behind the main port's app, both in this process."""
    state = ServerState(data_dir=tmp_path, runs=RunStore(tmp_path / "runs"), status="learning")
    scene = SceneServer(state, "127.0.0.1", 0)
    state.viser_port = scene.start()
    state.scene_path = "/scene/"
    try:
        with served_app(tmp_path, state) as served:
            yield InProcess(state, scene, served.port)
    finally:
        scene.stop()


def masked_frame(payload: bytes) -> bytes:
    """One client->server binary websocket frame (masked, as clients must)."""
    mask = os.urandom(4)
    n = len(payload)
    header = bytes([0x82, 0x80 | n]) if n < 126 else bytes([0x82, 0x80 | 126]) + n.to_bytes(2, "big")
    return header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def open_and_send_at_once(port: int, origin: str) -> bytes:
    """The handshake and a ShareUrlRequest in one packet, as a foreign page's script does; the answer."""
    key = base64.b64encode(os.urandom(16)).decode()
    request = (
        f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nOrigin: {origin}\r\n"
        f"Sec-WebSocket-Protocol: viser-v{viser.__version__}\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", port), timeout=10.0) as sock:
        sock.sendall(request + masked_frame(SHARE_REQUEST))
        answer = b""
        while b"\r\n\r\n" not in answer:
            chunk = sock.recv(4096)
            if not chunk:
                break
            answer += chunk
    return answer


def test_a_bare_viser_server_opens_its_share_tunnel_on_request(share_calls: list[tuple[Any, ...]]) -> None:
    """What the attack did on main (the recorder sees it): viser acts on ShareUrlRequest from anyone."""
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        answer = open_and_send_at_once(server.get_port(), FOREIGN_ORIGIN)
        assert answer.startswith(b"HTTP/1.1 101"), answer[:100]
        assert came_true(lambda: len(share_calls) > 0, 10.0), "viser did not try to open its tunnel"
        assert share_calls[0][0] == "share.viser.studio"
    finally:
        server.stop()


def test_the_internal_port_refuses_a_foreign_page_before_reading_any_message(
    in_process: InProcess, share_calls: list[tuple[Any, ...]]
) -> None:
    port = in_process.state.viser_port
    assert port is not None
    answer = open_and_send_at_once(port, FOREIGN_ORIGIN)
    assert answer.startswith(b"HTTP/1.1 403"), answer[:100]

    async def client_library() -> int | None:  # a websocket library's connect, without the proxy's secret
        try:
            async with websockets.connect(
                f"ws://127.0.0.1:{port}",
                origin=FOREIGN_ORIGIN,  # type: ignore[arg-type]
                subprotocols=[f"viser-v{viser.__version__}"],
                proxy=None,  # type: ignore[list-item]
            ) as ws:
                await ws.send(SHARE_REQUEST)
        except websockets.InvalidStatus as exc:
            return exc.response.status_code
        return None

    assert asyncio.run(client_library()) == 403
    time.sleep(1.0)  # what the bare server needed to act (the handler runs on viser's thread pool)
    assert share_calls == []
    assert in_process.state.scene_clients == 0


def test_a_proxied_scene_client_cannot_open_the_share_tunnel(
    in_process: InProcess, share_calls: list[tuple[Any, ...]]
) -> None:
    async def attack() -> None:
        client = SceneClient(in_process.port)
        await client.connect()
        await client.ws.send(SHARE_REQUEST)
        await client.send({"type": "ShareUrlDisconnect"})
        await client.send_camera()  # handled after the share messages: once counted, they were handled
        for _ in range(50):
            if in_process.state.scene_clients >= 1:
                break
            await client.receive(0.2)
        counted = in_process.state.scene_clients >= 1
        assert counted, "the proxied client was never counted"
        await client.receive(1.0)
        await client.close()

    asyncio.run(attack())
    assert share_calls == []
    infra = in_process.scene.server._websock_server
    assert not {m.__name__ for m in infra._incoming_handlers} & {"ShareUrlRequest", "ShareUrlDisconnect"}
    assert in_process.scene.server.request_share_url() is None and share_calls == []


# -- tokens ---------------------------------------------------------------------------------------
TOKEN = "right-token-1234"


@pytest.fixture()
def with_token(tmp_path: Path) -> Iterator[InProcess]:
    state = ServerState(data_dir=tmp_path, runs=RunStore(tmp_path / "runs"), status="learning")
    scene = SceneServer(state, "127.0.0.1", 0)
    state.viser_port = scene.start()
    try:
        with served_app(tmp_path, state, token=TOKEN) as served:
            yield InProcess(state, scene, served.port)
    finally:
        scene.stop()


def test_a_non_ascii_token_is_refused_with_403_never_500(with_token: InProcess) -> None:
    base = f"http://127.0.0.1:{with_token.port}"
    assert httpx.get(f"{base}/api/health?token={TOKEN}", timeout=10.0).status_code == 200
    assert httpx.get(f"{base}/api/health?token=%C3%A9t%C3%A9", timeout=10.0).status_code == 403
    raw = [(b"Authorization", "token été".encode())]
    assert httpx.get(f"{base}/api/health", headers=raw, timeout=10.0).status_code == 403
    cookie = [(b"Cookie", "bimanual_cmp_token=été".encode())]  # not a cookie the parser takes: no token
    assert httpx.get(f"{base}/api/health", headers=cookie, timeout=10.0).status_code in (401, 403)

    async def websocket(query: str) -> int | None:
        try:
            async with websockets.connect(
                f"ws://127.0.0.1:{with_token.port}/scene?{query}",
                subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
                proxy=None,
            ):
                return 101
        except websockets.InvalidStatus as exc:
            return exc.response.status_code

    assert asyncio.run(websocket("token=%C3%A9t%C3%A9")) == 403
    assert asyncio.run(websocket(f"token={TOKEN}")) == 101


def test_every_state_changing_operation_declares_415(in_process: InProcess) -> None:
    schema = httpx.get(f"http://127.0.0.1:{in_process.port}/openapi.json", timeout=10.0).json()
    posts = {path: op for path, item in schema["paths"].items() for method, op in item.items() if method == "post"}
    assert len(posts) >= 6
    missing = [path for path, op in posts.items() if "415" not in op["responses"]]
    assert not missing, missing
    answer = httpx.post(f"http://127.0.0.1:{in_process.port}/api/push", content="arm=left", timeout=10.0)
    assert answer.status_code == 415  # and it is what the guard answers


# -- slow clients ---------------------------------------------------------------------------------
SLOW_SOCKETS = 32


def test_slow_clients_meet_a_header_timeout_and_the_api_keeps_answering(tmp_path: Path) -> None:
    """Slowloris over loopback: 32 sockets sending their headers a byte at a time."""
    with served_app(tmp_path, header_timeout_s=1.0) as served:
        socks = [socket.create_connection(("127.0.0.1", served.port), timeout=10.0) for _ in range(SLOW_SOCKETS)]
        try:
            for s in socks:
                s.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n")
                s.settimeout(0.0)
            closed: set[int] = set()
            deadline = time.monotonic() + 30.0  # a ceiling against hangs; the timeout is 1 s
            while len(closed) < len(socks) and time.monotonic() < deadline:
                assert httpx.get(f"{served.base}/api/health", timeout=10.0).status_code == 200
                for i, s in enumerate(socks):
                    if i in closed:
                        continue
                    try:
                        s.sendall(b"X")  # one more byte of a header that never ends
                        if s.recv(1024) == b"":
                            closed.add(i)
                    except BlockingIOError:
                        pass
                    except OSError:
                        closed.add(i)
                time.sleep(0.2)
            assert len(closed) == len(socks), f"{len(socks) - len(closed)} slow sockets are still open"
        finally:
            for s in socks:
                s.close()


@pytest.mark.slow
def test_a_request_body_that_never_comes_gets_408(in_process: InProcess) -> None:
    with socket.create_connection(("127.0.0.1", in_process.port), timeout=30.0) as s:
        s.sendall(
            b"POST /api/push HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b"Content-Length: 100\r\n\r\n{"
        )
        answer = s.recv(4096)
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]


# -- many scene websockets ------------------------------------------------------------------------
def test_64_scene_websockets_get_the_cap_and_a_clear_refusal_and_the_api_answers(in_process: InProcess) -> None:
    cap = in_process.state.max_scene_clients
    assert cap == 32

    async def open_64() -> tuple[list[SceneClient], list[tuple[int | None, str]]]:
        clients = [SceneClient(in_process.port) for _ in range(64)]
        await asyncio.gather(*(c.connect() for c in clients))
        kept, refused = [], []
        for c in clients:
            try:
                await asyncio.wait_for(c.ws.recv(), timeout=10.0)
                kept.append(c)
            except websockets.ConnectionClosed as exc:
                refused.append((exc.rcvd.code if exc.rcvd else None, exc.rcvd.reason if exc.rcvd else ""))
        return kept, refused

    async def scenario() -> None:
        kept, refused = await open_64()
        assert len(kept) == cap and len(refused) == 64 - cap, (len(kept), refused[:3])
        assert all(code == 1013 and "try again later" in reason for code, reason in refused), refused[:3]
        async with httpx.AsyncClient(timeout=10.0) as client:
            health = await client.get(f"http://127.0.0.1:{in_process.port}/api/health")
        assert health.status_code == 200
        await kept[0].close()
        assert came_true(lambda: in_process.state.scene_sockets == cap - 1, 10.0)
        late = SceneClient(in_process.port)  # a place freed: the next one gets in
        await late.connect()
        await asyncio.wait_for(late.ws.recv(), timeout=10.0)
        for c in [*kept[1:], late]:
            await c.close()

    asyncio.run(scenario())
    assert came_true(lambda: in_process.state.scene_sockets == 0, 10.0)
