"""The 3D scene on the main port: viser's page and websocket proxied under ``/scene``.

viser runs its own web server and checks no ``Origin``. So it is bound to loopback on an internal port,
and the browser only ever talks to the main port: ``GET /scene/`` returns viser's page, whose client
then opens its websocket at ``/scene`` (the page's own address). Both pass the main port's
AccessGuard (Host, Origin, token) first; this module then forwards the bytes both ways.

The internal port itself is guarded too (a page in the user's browser can reach 127.0.0.1): the proxy
sends a per-process secret header, and ``guard_internal_port`` closes any viser connection that does
not carry it, at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
from typing import Any

import httpx
import viser
import websockets
from fastapi import APIRouter, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import connect

from app.server.api.common import State
from app.server.state import ServerState

#: Where the main port serves the scene.
SCENE_PATH = "/scene/"
#: The header with which the proxy identifies itself to the internal viser port.
PROXY_HEADER = "X-Bimanual-Cmp-Proxy"
#: A secret of this server process (the internal port accepts only connections that carry it).
PROXY_SECRET = secrets.token_urlsafe(24)
MAX_MESSAGE_BYTES = 50 * 1024 * 1024  # as viser's own limit

log = logging.getLogger(__name__)
router = APIRouter(include_in_schema=False)


def internal_url(state: ServerState, scheme: str, path: str = "") -> str | None:
    if state.viser_port is None:
        return None
    return f"{scheme}://127.0.0.1:{state.viser_port}/{path}"


@router.get("/scene")
def scene_redirect() -> RedirectResponse:
    return RedirectResponse(SCENE_PATH, status_code=307)


@router.get("/scene/{path:path}")
async def scene_page(state: State, path: str) -> Response:
    """viser's page (and any file it asks for), from the internal port."""
    url = internal_url(state, "http", path)
    if url is None:
        return Response("the 3D scene is not running", status_code=503, media_type="text/plain")
    try:
        async with httpx.AsyncClient(timeout=10.0, trust_env=False) as client:
            upstream = await client.get(url, headers={PROXY_HEADER: PROXY_SECRET})
    except httpx.HTTPError as exc:
        log.warning("the scene page could not be fetched: %s", exc)
        return Response("the 3D scene does not answer", status_code=502, media_type="text/plain")
    kept = {k: v for k, v in upstream.headers.items() if k.lower() in ("content-type", "cache-control")}
    return Response(upstream.content, status_code=upstream.status_code, headers=kept)


@router.websocket("/scene")
async def scene_socket(websocket: WebSocket) -> None:
    """A browser's scene websocket, forwarded to viser (after AccessGuard checked Host, Origin and token)."""
    state: ServerState = websocket.app.state.server
    url = internal_url(state, "ws")
    offered = [p.strip() for p in websocket.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
    wanted = [p for p in offered if p.startswith("viser-v")]
    if url is None or not wanted:
        await websocket.close(code=1008, reason="no scene, or not a viser client")
        return
    try:
        upstream = await connect(
            url,
            subprotocols=wanted,  # type: ignore[arg-type]
            additional_headers={PROXY_HEADER: PROXY_SECRET},
            max_size=MAX_MESSAGE_BYTES,
            compression=None,
            proxy=None,
        )
    except (OSError, websockets.WebSocketException) as exc:
        log.warning("the scene websocket could not be opened: %s", exc)
        await websocket.close(code=1011, reason="the 3D scene does not answer")
        return
    await websocket.accept(subprotocol=upstream.subprotocol)
    async with upstream:
        to_viser = asyncio.create_task(_browser_to_viser(websocket, upstream))
        to_browser = asyncio.create_task(_viser_to_browser(upstream, websocket))
        _, pending = await asyncio.wait({to_viser, to_browser}, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, websockets.WebSocketException):
                await task
    with contextlib.suppress(RuntimeError, WebSocketDisconnect):  # the browser may have gone already
        await websocket.close()


async def _browser_to_viser(websocket: WebSocket, upstream: Any) -> None:
    with contextlib.suppress(WebSocketDisconnect, websockets.ConnectionClosed):
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            await upstream.send(data if data is not None else message.get("text", ""))


async def _viser_to_browser(upstream: Any, websocket: WebSocket) -> None:
    with contextlib.suppress(WebSocketDisconnect, websockets.ConnectionClosed, RuntimeError):
        async for data in upstream:
            if isinstance(data, bytes):
                await websocket.send_bytes(data)
            else:
                await websocket.send_text(data)


def guard_internal_port(server: viser.ViserServer) -> bool:
    """Close, at once, every connection to the internal viser port that does not come from the proxy.

    Uses viser 1.1's websocket server internals (``_websock_server._live_connections``); returns False
    (and logs) when they are not there, so the guard's absence is visible.
    """
    infra = getattr(server, "_websock_server", None)
    live = getattr(infra, "_live_connections", None)
    if infra is None or not isinstance(live, dict):
        log.warning("cannot guard the internal scene port (viser internals changed): loopback only")
        return False

    async def check(conn: Any) -> None:
        connection = live.get(conn.client_id)
        request = getattr(connection, "request", None)
        given = request.headers.get(PROXY_HEADER) if request is not None else None
        if given is None or not secrets.compare_digest(given, PROXY_SECRET):
            log.info("closed a direct connection to the internal scene port")
            await connection.close(1008, "connect through the main port")  # type: ignore[union-attr]

    infra.on_client_connect(check)
    return True
