"""The live demo's server: the API, the landing page and the 3D scene on one port, and the live session.

``serve`` is what ``python -m app serve`` runs. It answers HTTP at once; the CMP is loaded (or learned,
a few seconds) in a background thread, and the supervised control-loop process starts when it is
ready. Until then the API reports the learning progress and answers 503 where it needs the session.
The scene server (viser) listens on loopback only; the main port proxies it under ``/scene``
(app.server.proxy), behind the Host/Origin/token checks of app.server.security.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import secrets
import signal
import socket
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, Protocol

from app.errors import BimanualCmpError, StorageError
from app.robot import DEFAULT_LOAD_KG
from app.server import STATIC_DIR
from app.server.pacing import freeze_long_lived
from app.server.runlog import RunLimits
from app.server.security import (
    DEFAULT_MAX_SCENE_CLIENTS,
    HEADER_TIMEOUT_S,
    MAX_HEADER_BYTES,
    TOKEN_ENV,
    AccessPolicy,
    is_loopback,
    timed_protocol,
)
from app.warmup import TickCompiler

if TYPE_CHECKING:
    from app.server.compare import RigSpec
    from app.server.state import ServerState

#: The scene server's address: loopback only (the main port proxies it under /scene).
INTERNAL_HOST = "127.0.0.1"
#: How much nicer than the loop process the web side runs (the loop keeps the normal priority).
WEB_NICE = 5
#: Seconds uvicorn waits for open connections at shutdown.
GRACEFUL_SHUTDOWN_S = 3
#: An idle kept-alive connection is closed after this long [s].
KEEP_ALIVE_S = 5
#: Connections and tasks at once on the main port; beyond, uvicorn answers 503 at once (the scene's
#: websockets are capped lower, by --max-scene-clients).
MAX_CONNECTIONS = 256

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


def start_scene(state: ServerState, host: str, port: int, n_rigs: int = 1, shadows: bool = True) -> Scene | None:
    """Start the 3D scene on host:port and record its port in state; None if there is no scene module.

    Raises:
        RuntimeError: the scene could not listen on the port (SceneServer's refusal).
    """
    from app.server.proxy import SCENE_PATH  # here: viser and FastAPI load after the compiler started

    try:
        from app.server.scene import SceneServer
    except ImportError as exc:
        log.warning("no 3D scene (app.server.scene cannot be imported: %s); serving without it", exc)
        return None
    scene = SceneServer(state, host, port, n_rigs, shadows)
    state.viser_port = scene.start()  # guarded: only the proxy passes its handshake, no share handlers
    state.scene_path = SCENE_PATH
    return scene


def run_session(
    state: ServerState,
    folder: Path,
    lock: threading.Lock,
    stopping: threading.Event,
    in_process: bool = False,
    redundant: bool = False,
    load_kg: float = DEFAULT_LOAD_KG,
    compare: tuple[RigSpec, ...] = (),
    compiler: TickCompiler | None = None,
) -> None:
    """Load or learn the CMP, then start the live session and publish it in state (background thread).

    A load with no CMP of its own but a learned family around it (``learn --loads``) runs the CMP the
    GPR predicts (app.family), stored beside the learned ones as ``*_gpr.npz`` for the session process.
    compiler: the tick's compilation (app.warmup), if already started; else it starts here.
    """
    from tqdm import tqdm

    from app.cmp.store import cmp_filename
    from app.family import cmp_for_load, describe_generalized
    from app.server.remote import SessionProcess
    from app.server.session import LiveSession, SessionAPI

    bar: list[Any] = []

    def progress(k: int, n: int) -> None:
        state.learning_progress = min(max(k / max(n, 1), 0.0), 1.0)
        if not bar:
            bar.append(tqdm(total=100, desc="learning the CMP", unit="%", file=sys.stderr, mininterval=0.5))
        bar[0].update(int(100 * state.learning_progress) - bar[0].n)  # update() honours mininterval

    state.status = "learning"
    # the tick compiles (or loads from numba's cache) in two processes of their own meanwhile (app.warmup)
    compiler = compiler or start_compiler(redundant)
    state.doing = "learning the CMP and compiling the control law"
    try:
        if not (folder / cmp_filename(load_kg, redundant)).exists():
            # the learning's inverse kinematics runs compiled code the compiler builds first: it waits for
            # that and loads it from numba's cache, instead of compiling it a third time beside the two
            state.doing = "waiting for the compiled kinematics, then learning the CMP"
            print("no stored CMP for this load: generalizing or learning it (a few seconds)...", flush=True)
            compiler.wait_for_kinematics()
            compiler.wait_for_a_free_core()  # on two cores: once the first compile process has ended
            state.doing = "learning the CMP and compiling the control law"
        robot, chosen = cmp_for_load(load_kg, redundant, folder, progress)
        cmp = chosen.cmp
        if chosen.path is None:
            path = folder / cmp_filename(load_kg, redundant).replace(".npz", "_gpr.npz")
            cmp.save(path)
            print(describe_generalized(load_kg, chosen), flush=True)
            state.extra.update(cmp_source="generalized", gpr_torque_std_nm=f"{chosen.torque_std_nm:.3g}")
        else:
            path = chosen.path
        if bar:
            bar[0].update(100 - bar[0].n)
            bar[0].close()
        state.learning_progress = 1.0
        state.extra["cmp_file"] = path.name
        session: SessionAPI
        remote: SessionProcess | None = None
        if not in_process:  # the loop gets a process (and a core) of its own: the web threads cannot stall it
            # launched now: it imports, loads the CMP and builds its reference while the law still compiles
            # (the reference on the kinematics and the pseudo-inverse, waited for here, so that it loads them
            # from numba's cache), and builds its rigs (whose first tick loads the law) once the gate opens
            compiler.wait_for_kinematics()
            gate = mp.get_context("spawn").Event()
            remote = SessionProcess(robot, path, state.runs, state.runs.limits, compare, gate=gate)
            remote.launch()
        try:
            if compiler.running:
                state.doing = "compiling the control law (a first start; numba caches it)"
                print("waiting for the control law's compilation...", flush=True)
            outcome = "ready" if compiler.wait() else "not compiled ahead: the loop compiles it"
        finally:
            if remote is not None:
                gate.set()
        print(f"control law {outcome} after {compiler.elapsed_s():.1f} s", flush=True)
        state.doing = "starting the control loop"
        if remote is None:
            live = LiveSession(robot, cmp, state.runs, compare=compare)
            live.start()
            session = live
        else:
            remote.wait_started()
            session = remote
        with lock:
            if stopping.is_set():
                session.stop()
                return
            state.session = session
            state.status = "running"
        freeze_long_lived()  # what a started server holds lives as long as it (an in-process loop waits once)
        print(f"live session running ({path.name}, load {cmp.load_kg:g} kg)", flush=True)
        if compare:
            names = ", ".join(r.name for r in compare)
            print(f"compare mode: {len(compare)} rigs in lockstep ({names}); the first is the main rig", flush=True)
    except (BimanualCmpError, OSError, RuntimeError) as exc:  # reported through /api/health; serving goes on
        state.status = "error"
        state.error = f"{type(exc).__name__}: {exc}"
        print(f"error: the live session could not start: {state.error}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class ServeOptions:
    """Everything ``python -m app serve`` takes (checked by the CLI before anything starts).

    Attributes:
        host: address to bind (127.0.0.1 unless told otherwise).
        port: the main port: the landing page, the API and the 3D scene under /scene.
        viser_port: the scene server's internal port (always bound to 127.0.0.1).
        data: the data folder (None: $BIMANUAL_CMP_DATA or ./data).
        redundant: 7-joint arms (E1 unlocked) with the null-space posture task.
        token: the token every request needs (None: $BIMANUAL_CMP_TOKEN; generated when bound beyond loopback).
        allow_hosts: further names the Host header may carry.
        limits: recording caps, free space and retention.
        load_kg: the load per arm [kg] (learned, or generalized from a learned family: run_session).
        max_scene_clients: scene websockets forwarded at once; more are refused (code 1013, the reason).
        compare: compare mode's rigs (app.server.compare), the main one first; empty: one rig.
        shadows: whether the scene's lights cast shadows (a browser rendering WebGL in software draws a
            frame about three times faster without them).
    """

    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int = 8080
    data: str | None = None
    redundant: bool = False
    token: str | None = None
    allow_hosts: tuple[str, ...] = ()
    limits: RunLimits = field(default_factory=RunLimits)
    load_kg: float = DEFAULT_LOAD_KG
    max_scene_clients: int = DEFAULT_MAX_SCENE_CLIENTS
    compare: tuple[RigSpec, ...] = ()
    shadows: bool = True


def start_compiler(redundant: bool) -> TickCompiler:
    """Start compiling the live tick in the background (app.warmup), unless an earlier start left it in
    numba's cache, and say which."""
    compiler = TickCompiler(redundant).start()
    if compiler.cached:
        print("the control law is in numba's cache (compiled on an earlier start)", flush=True)
    else:
        print("compiling the control law in the background (two processes; numba caches it for the next start)",
              flush=True)  # fmt: skip
    return compiler


def resolve_token(host: str, given: str | None) -> str | None:
    """The token of a server: --token, else $BIMANUAL_CMP_TOKEN, else a new one beyond loopback."""
    token = given or os.environ.get(TOKEN_ENV) or None
    if token is None and not is_loopback(host):
        token = secrets.token_urlsafe(24)
    return token


def serve(options: ServeOptions) -> int:
    """Run the live demo until Ctrl-C; returns the process exit code (2: bad data folder or busy port)."""
    from app.cmp.store import data_dir

    try:
        folder = data_dir(options.data)
    except StorageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    host, port = options.host, options.port
    try:
        sock = bind_port(host, port)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        print(
            f"error: cannot listen on {host}:{port}: {reason} (is another server running? pick another --port)",
            file=sys.stderr,
        )
        return 2
    # first, so that it runs while the web side imports and starts (stopped below if the server cannot start)
    compiler = start_compiler(options.redundant)

    import uvicorn

    from app.server.api import create_app
    from app.server.runlog import RunStore
    from app.server.state import ServerState

    token = resolve_token(host, options.token)
    policy = AccessPolicy.for_bind(host, port, token, options.allow_hosts)
    state = ServerState(
        data_dir=folder, runs=RunStore(folder / "runs", options.limits), max_scene_clients=options.max_scene_clients
    )
    lock, stopping, scene_up = threading.Lock(), threading.Event(), threading.Event()

    def learn_then_run() -> None:  # nothing is learned, and the compiling stops, for a server that refuses to start
        scene_up.wait()
        if not stopping.is_set():
            run_session(
                state, folder, lock, stopping, False, options.redundant, options.load_kg, options.compare, compiler
            )

    # the learning thread starts the loop process; both keep this thread's priority ...
    worker = threading.Thread(target=learn_then_run, name="learn", daemon=True)
    worker.start()
    lower_web_priority()  # ... while the web side (this thread, and the threads it starts) yields to them

    started = False
    try:
        scene = start_scene(state, INTERNAL_HOST, options.viser_port, max(len(options.compare), 1), options.shadows)
        started = True
    except RuntimeError as exc:
        sock.close()
        print(f"error: the 3D scene cannot start on {options.viser_port}: {exc} (see --viser-port)", file=sys.stderr)
        return 2
    except OSError as exc:  # a broken scene must not take the API down
        log.warning("the 3D scene failed to start (%s: %s); serving without it", type(exc).__name__, exc)
        scene, started = None, True
    finally:  # the learning thread goes on only for a server that is starting
        if not started:
            stopping.set()
            compiler.stop()
        scene_up.set()

    shown = f"http://{url_host(host)}:{port}"
    query = f"?token={token}" if token else ""
    if not is_loopback(host):
        print(f"warning: bound to {host}: reachable from the network; every request needs the token", flush=True)
    print(f"landing page: {shown}/{query}", flush=True)
    print(f"API docs:     {shown}/docs{query}", flush=True)
    if state.scene_path is not None:
        print(f"3D scene:     {shown}{state.scene_path}{query}", flush=True)
    print(f"data folder:  {folder}   (Ctrl-C stops)", flush=True)

    app = create_app(state, STATIC_DIR, policy)
    server = uvicorn.Server(server_config(app))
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
        builder = getattr(app.state, "artefacts", None)
        if builder is not None:  # no export build outlives the server
            builder.stop()
        sock.close()
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    print("stopped", flush=True)
    return code


def server_config(app: Any, header_timeout_s: float = HEADER_TIMEOUT_S, **extra: Any) -> Any:
    """uvicorn's configuration of the main port: h11 with header, body and keep-alive timeouts, limits.

    Returns:
        a uvicorn.Config (extra: further uvicorn options, e.g. host and port for tests).
    """
    import uvicorn

    return uvicorn.Config(
        app,
        http=timed_protocol(header_timeout_s),
        h11_max_incomplete_event_size=MAX_HEADER_BYTES,
        timeout_keep_alive=KEEP_ALIVE_S,
        limit_concurrency=MAX_CONNECTIONS,
        log_level="warning",
        access_log=False,
        lifespan="off",
        timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
        **extra,
    )


def lower_web_priority() -> None:
    """Raise the niceness of the calling thread (on Linux niceness is per thread; new threads inherit it).

    The loop process was (or will be) spawned by a thread started before this call, so it keeps the
    normal priority: on a busy machine the kernel then prefers the 1 kHz loop to the web side.
    """
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(os.PRIO_PROCESS, 0) + WEB_NICE)
    except OSError as exc:
        log.warning("could not lower the web side's priority: %s", exc)


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


__all__ = ["ServeOptions", "serve"]
