"""The live demo's server: the API and landing page (uvicorn), the 3D scene (viser) and the live session.

``serve`` is what ``python -m app serve`` runs. It answers HTTP at once; the CMP is loaded (or learned,
a few seconds) in a background thread, and the control loop starts when it is ready. Until then the
API reports the learning progress and answers 503 where it needs the session.
"""

from __future__ import annotations

import logging
import signal
import socket
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, Protocol

from app.errors import BimanualCmpError, StorageError
from app.server import STATIC_DIR

if TYPE_CHECKING:
    from app.server.state import ServerState

#: Seconds uvicorn waits for open connections at shutdown.
GRACEFUL_SHUTDOWN_S = 3

log = logging.getLogger(__name__)


class Scene(Protocol):
    """What serve needs of app.server.scene.SceneServer."""

    def start(self) -> int: ...

    def stop(self) -> None: ...


def bind_port(host: str, port: int) -> socket.socket:
    """A listening TCP socket on host:port (so a busy port is found before anything starts).

    Raises:
        OSError: the host does not resolve or the port is taken.
    """
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does; a live listener still refuses
        sock.bind(address)
        sock.listen(128)
    except OSError:
        sock.close()
        raise
    return sock


def url_host(host: str) -> str:
    """The host part of a URL a person can open for a bind address."""
    if host in ("", "0.0.0.0", "::"):
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


def start_scene(state: ServerState, host: str, port: int) -> Scene | None:
    """Start the 3D scene on host:port and record its port in state; None if there is no scene module.

    Raises:
        RuntimeError: the scene could not listen on the port (SceneServer's refusal).
    """
    try:
        from app.server.scene import SceneServer
    except ImportError as exc:
        log.warning("no 3D scene (app.server.scene cannot be imported: %s); serving without it", exc)
        return None
    scene: Scene = SceneServer(state, host, port)
    state.viser_port = scene.start()
    return scene


def run_session(
    state: ServerState,
    folder: Path,
    lock: threading.Lock,
    stopping: threading.Event,
    in_process: bool = False,
    redundant: bool = False,
) -> None:
    """Load or learn the CMP, then start the live session and publish it in state (background thread)."""
    from tqdm import tqdm

    from app.cmp.store import cmp_filename
    from app.learning import load_or_learn
    from app.robot import DEFAULT_LOAD_KG
    from app.server.remote import SessionProcess
    from app.server.session import LiveSession, SessionAPI

    bar: list[Any] = []

    def progress(k: int, n: int) -> None:
        state.learning_progress = min(max(k / max(n, 1), 0.0), 1.0)
        if not bar:
            bar.append(tqdm(total=100, desc="learning the CMP", unit="%", file=sys.stderr, mininterval=0.5))
        bar[0].update(int(100 * state.learning_progress) - bar[0].n)  # update() honours mininterval

    load_kg = DEFAULT_LOAD_KG  # the paper's task
    state.status = "learning"
    try:
        if not (folder / cmp_filename(load_kg, redundant)).exists():
            print("no stored CMP: learning it (a few seconds)...", flush=True)
        robot, cmp, path = load_or_learn(load_kg, redundant, folder=folder, progress=progress)
        if bar:
            bar[0].update(100 - bar[0].n)
            bar[0].close()
        state.learning_progress = 1.0
        state.extra["cmp_file"] = path.name
        session: SessionAPI
        if in_process:
            live = LiveSession(robot, cmp, state.runs)
            live.start()
            session = live
        else:  # the loop gets a process (and a core) of its own: the web threads cannot stall it
            remote = SessionProcess(robot, path, state.runs)
            remote.start()
            session = remote
        with lock:
            if stopping.is_set():
                session.stop()
                return
            state.session = session
            state.status = "running"
        print(f"live session running ({path.name}, load {cmp.load_kg:g} kg)", flush=True)
    except (BimanualCmpError, OSError, RuntimeError) as exc:  # reported through /api/health; serving goes on
        state.status = "error"
        state.error = f"{type(exc).__name__}: {exc}"
        print(f"error: the live session could not start: {state.error}", file=sys.stderr, flush=True)


def serve(host: str, port: int, viser_port: int, data: str | None, redundant: bool = False) -> int:
    """Run the live demo until Ctrl-C; returns the process exit code (2: bad data folder or busy port).

    Args:
        host: address to bind (127.0.0.1 unless told otherwise).
        port: port of the landing page and the API.
        viser_port: port of the 3D scene.
        data: the data folder (None: $BIMANUAL_CMP_DATA or ./data).
        redundant: 7-joint arms (E1 unlocked) with the null-space posture task.
    """
    from app.cmp.store import data_dir

    try:
        folder = data_dir(data)
    except StorageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        sock = bind_port(host, port)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        print(
            f"error: cannot listen on {host}:{port}: {reason} (is another server running? pick another --port)",
            file=sys.stderr,
        )
        return 2

    import uvicorn

    from app.server.api import create_app
    from app.server.runlog import RunStore
    from app.server.state import ServerState

    state = ServerState(data_dir=folder, runs=RunStore(folder / "runs"))
    try:
        scene = start_scene(state, host, viser_port)
    except RuntimeError as exc:
        sock.close()
        print(f"error: the 3D scene cannot start on {host}:{viser_port}: {exc} (see --viser-port)", file=sys.stderr)
        return 2
    except OSError as exc:  # a broken scene must not take the API down
        log.warning("the 3D scene failed to start (%s: %s); serving without it", type(exc).__name__, exc)
        scene = None

    lock, stopping = threading.Lock(), threading.Event()
    worker = threading.Thread(
        target=run_session, args=(state, folder, lock, stopping, False, redundant), name="learn", daemon=True
    )
    worker.start()

    shown = url_host(host)
    print(f"landing page: http://{shown}:{port}/", flush=True)
    print(f"API docs:     http://{shown}:{port}/docs", flush=True)
    if state.viser_port is not None:
        print(f"3D scene:     http://{shown}:{state.viser_port}/", flush=True)
    print(f"data folder:  {folder}   (Ctrl-C stops)", flush=True)

    config = uvicorn.Config(
        create_app(state, STATIC_DIR),
        log_level="warning",
        access_log=False,
        lifespan="off",
        timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
    )
    server = uvicorn.Server(config)
    previous_term: Any = None
    if threading.current_thread() is threading.main_thread():
        # uvicorn re-raises the signal that stopped it; make SIGTERM end here like Ctrl-C, with cleanup
        previous_term = signal.signal(signal.SIGTERM, _interrupt)
    code = 0
    try:
        server.run(sockets=[sock])
    except KeyboardInterrupt:
        pass
    except SystemExit as exc:  # uvicorn exits when it cannot start
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        print("stopping...", flush=True)
        with lock:
            stopping.set()
            session = state.session
        if session is not None:
            recording = session.snapshot().recording if session.health().ready else None
            session.stop()  # closes a recording in progress, so its log is complete
            if recording is not None:
                print(f"closed the recording {recording}", flush=True)
        if scene is not None:
            scene.stop()
        sock.close()
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    print("stopped", flush=True)
    return code


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


__all__ = ["serve"]
