"""The HTTP API of the live demo (FastAPI): state, switches, gains, pushes, metrics, CMPs and run logs.

Everything lives under ``/api``; the OpenAPI page is ``/docs``; ``/`` is the landing page and
``/static`` its files. The API never touches the simulation directly: it reads the session's
immutable snapshot and queues commands, then waits (a few ms) until the loop has published a
snapshot taken after them, so a response already shows the effect of its request.

Errors are JSON ``{"detail": "..."}``: 400 for values the domain refuses (app.errors.InputError),
404 for unknown names, 409 for stored files that cannot be used, 413 for bodies above
:data:`MAX_BODY_BYTES`, 422 for requests that do not match their model, 503 while the CMP is still
being learned.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import FastAPI, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, StrictBool, model_validator
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app import __version__
from app.cmp import CMP
from app.control import VARIANTS, VFT_TRANSLATIONS, Gains, Switches, VftTranslation
from app.errors import BimanualCmpError, InputError, ModelMismatchError, StorageError, UnknownNameError
from app.robot import ARMS
from app.server.runlog import RUN_ID_PATTERN, check_run_id
from app.server.session import (
    Command,
    Pause,
    PlayTrajectory,
    Reset,
    ScriptedPush,
    SessionAPI,
    SetGains,
    SetSwitches,
    SetTranslation,
    Snapshot,
    StartRecording,
    StopRecording,
)
from app.server.state import ServerState
from app.sim import PushProfile

#: Largest request body accepted, for every request [bytes].
MAX_BODY_BYTES = 16 * 1024
#: Stored CMP files the API serves: exactly the names app.learning.cmp_filename produces (stem).
CMP_NAME_PATTERN = re.compile(r"^cmp_[67]dof_\d{1,3}\.\d{2}kg$")
#: How long a command request waits for the loop to apply it [s].
APPLY_TIMEOUT_S = 1.0
#: Events returned with the metrics.
METRICS_EVENTS = 20
#: Bounds that keep request numbers physical (PushProfile checks the rest with its own messages).
MAX_PUSH_START_S = 600.0
MAX_DIRECTION_COMPONENT = 1e6

VariantName = Literal["none", "rec", "biman", "vft", "entire"]
#: Path parameters (checked against their patterns in the endpoints, for a 400 with the expected form).
CmpName = Annotated[str, PathParam(max_length=64, description="a CMP name from GET /api/cmps")]
RunId = Annotated[str, PathParam(max_length=64, description=f"a run id ({RUN_ID_PATTERN.pattern})")]


# -- models: common --------------------------------------------------------------------------------
class RequestModel(BaseModel):
    """Base of request bodies: unknown fields and NaN/inf are refused."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ErrorResponse(BaseModel):
    """Why a request was refused."""

    detail: str


class ValidationIssue(BaseModel):
    """One problem found in a request that does not match its model."""

    loc: list[str | int]
    msg: str
    type: str


class ValidationErrorResponse(BaseModel):
    """A request that does not match its model (422): a summary and every issue."""

    detail: str
    errors: list[ValidationIssue]


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorResponse, "description": "a value the controller or the experiment refuses"},
    413: {"model": ErrorResponse, "description": f"request body above {MAX_BODY_BYTES} bytes"},
    422: {"model": ValidationErrorResponse, "description": "the request does not match its model"},
}
SESSION_RESPONSES: dict[int | str, dict[str, Any]] = {
    **ERROR_RESPONSES,
    503: {"model": ErrorResponse, "description": "the live session is not ready (the CMP is being learned)"},
}


# -- models: health, state, metrics ----------------------------------------------------------------
class HealthResponse(BaseModel):
    """Whether the server is up and what it is doing."""

    status: Literal["starting", "learning", "running", "error"]
    ready: bool = Field(description="the live session runs and accepts commands")
    learning_progress: float = Field(description="0..1 while the CMP is learned")
    error: str | None
    viser_port: int | None = Field(description="port of the 3D scene, None if it is not running")
    scene_clients: int
    loop_rate_hz: float | None = Field(description="measured rate of the control loop over the last ~2 s")
    version: str


class SwitchesModel(BaseModel):
    """Which feed-forward terms of tau_ff are on."""

    tau_rec: bool
    tau_biman: bool
    tau_vft: bool


class GainsModel(BaseModel):
    """All gains of the controller (SI units; see app.controller.Gains for their limits)."""

    K_q_nm_per_rad: float
    damping_ratio: float
    K_abs_pos_n_per_m: float
    K_abs_rot_nm_per_rad: float
    K_rel_pos_n_per_m: float
    K_rel_rot_nm_per_rad: float
    D_abs_pos_ns_per_m: float
    D_abs_rot_nms_per_rad: float
    D_rel_pos_ns_per_m: float
    D_rel_rot_nms_per_rad: float


class ArmVectors(BaseModel):
    """One 3-vector per arm (world frame)."""

    left: list[float]
    right: list[float]


class JointTerms(BaseModel):
    """The torque terms of the last tick, one value per joint [Nm]."""

    tau_rec: list[float]
    tau_biman: list[float]
    tau_vft: list[float]
    tau_ff: list[float]
    tau_u: list[float]
    tau_measured: list[float]


class StateResponse(BaseModel):
    """The live state as of the latest snapshot (published at about 60 Hz)."""

    tick: int
    sim_t_s: float
    traj_t_s: float
    task_duration_s: float
    paused: bool
    playing: bool
    safety_stop: bool
    switches: SwitchesModel
    variant: str | None = Field(description="the paper's variant these switches form, if any")
    vft_translation: str = Field(description=f"what tau_vft copies: one of {', '.join(VFT_TRANSLATIONS)}")
    gains: GainsModel
    recording: str | None = Field(description="id of the run being recorded")
    e_abs_m: float = Field(description="|absolute position error|")
    e_rel_m: float = Field(description="|relative position error|")
    e_rel_rot_rad: float
    applied_n: ArmVectors = Field(description="true external force on each arm [N]")
    estimated_n: ArmVectors = Field(description="force the controller estimates from its torque sensors [N]")
    tcp_m: ArmVectors
    joint_names: list[str]
    q: list[float]
    q_d: list[float]
    terms: JointTerms


class LoopSummary(BaseModel):
    """Timing of the control loop, measured in it."""

    rate_hz: float
    lag_p50_ms: float
    lag_p99_ms: float
    tick_p50_us: float
    tick_p99_us: float
    overruns: float
    ticks: float


class SessionEvent(BaseModel):
    """Something the session reported (safety stop, reset, recording, refused command...)."""

    t_wall: float
    sim_t_s: float
    kind: str
    message: str


class MetricsResponse(BaseModel):
    """The numbers a dashboard shows, plus the last events. Per-arm lists are in ``arms`` order."""

    sim_t_s: float
    traj_t_s: float
    e_abs_m: float
    e_rel_m: float
    e_rel_rot_rad: float
    arms: list[str]
    applied_n: list[float] = Field(description="|true external force| per arm [N]")
    estimated_n: list[float] = Field(description="|estimated external force| per arm [N]")
    safety_stop: bool
    paused: bool
    playing: bool
    recording: str | None
    switches: SwitchesModel
    loop: LoopSummary
    events: list[SessionEvent]


class HistoryResponse(BaseModel):
    """The last ~20 s at 50 Hz: errors, force magnitudes per arm and the terms on one joint."""

    arms: list[str]
    t_s: list[float]
    e_abs_m: list[float]
    e_rel_m: list[float]
    applied_n: list[list[float]]
    estimated_n: list[list[float]]
    terms_joint: str = Field(description="the joint of terms (tau_rec, tau_biman, tau_vft)")
    terms: list[list[float]]


# -- models: commands ------------------------------------------------------------------------------
class SwitchesRequest(RequestModel):
    """Either a variant of the paper, or any of the three switches (the others keep their value)."""

    variant: VariantName | None = None
    tau_rec: StrictBool | None = None
    tau_biman: StrictBool | None = None
    tau_vft: StrictBool | None = None
    vft_translation: VftTranslation | None = Field(
        None, description=f"what tau_vft copies: one of {', '.join(VFT_TRANSLATIONS)} (force: the paper's)"
    )

    @model_validator(mode="after")
    def one_form(self) -> SwitchesRequest:
        booleans = (self.tau_rec, self.tau_biman, self.tau_vft)
        if self.variant is not None and any(b is not None for b in booleans):
            raise ValueError("give either a variant or switches, not both")
        if self.variant is None and all(b is None for b in booleans) and self.vft_translation is None:
            raise ValueError("give a variant, vft_translation, or at least one of tau_rec, tau_biman, tau_vft")
        return self


class SwitchesResponse(BaseModel):
    """The switches now in force."""

    switches: SwitchesModel
    variant: str | None
    vft_translation: str
    applied: bool = Field(description="the loop applied the change before this response")


class GainsUpdate(RequestModel):
    """Any subset of the gains; the others keep their value. Checked as a whole by Gains."""

    K_q_nm_per_rad: float | None = None
    damping_ratio: float | None = None
    K_abs_pos_n_per_m: float | None = None
    K_abs_rot_nm_per_rad: float | None = None
    K_rel_pos_n_per_m: float | None = None
    K_rel_rot_nm_per_rad: float | None = None
    D_abs_pos_ns_per_m: float | None = None
    D_abs_rot_nms_per_rad: float | None = None
    D_rel_pos_ns_per_m: float | None = None
    D_rel_rot_nms_per_rad: float | None = None


class GainsResponse(BaseModel):
    """The gains now in force."""

    gains: GainsModel
    applied: bool


ControlAction = Literal["pause", "resume", "reset", "play", "stop"]


class ControlRequest(RequestModel):
    """pause/resume the simulation, reset it to the start of the task, play/stop the trajectory."""

    action: ControlAction


class ControlResponse(BaseModel):
    """The loop's run state after the action."""

    action: ControlAction
    paused: bool
    playing: bool
    sim_t_s: float
    traj_t_s: float
    applied: bool


class PushRequest(RequestModel):
    """A scripted push F(t) = peak sin^2(pi (t - start) / duration), as in ``python -m app experiment``."""

    arm: Literal["left", "right"] = "left"
    direction: tuple[float, float, float] = Field(
        default=(0.0, 1.0, 0.0), description="world direction, normalised by the server"
    )
    peak_n: float = Field(default=20.0, description="peak force [N]")
    start_s: float = Field(default=0.0, ge=0.0, le=MAX_PUSH_START_S, description="delay from now [s]")
    duration_s: float = Field(default=4.0, description="length of the bump [s]")

    @model_validator(mode="after")
    def bounded_direction(self) -> PushRequest:
        if any(abs(c) > MAX_DIRECTION_COMPONENT for c in self.direction):
            raise ValueError(f"direction components must be within +-{MAX_DIRECTION_COMPONENT:g}")
        return self


class PushResponse(BaseModel):
    """The push as the loop runs it."""

    arm: str
    direction: list[float] = Field(description="unit vector")
    peak_n: float
    start_s: float
    duration_s: float
    sim_t_s: float = Field(description="simulation time when the push was queued")
    applied: bool


# -- models: CMPs ----------------------------------------------------------------------------------
class CMPInfo(BaseModel):
    """What a stored CMP is: its task parameter, size, provenance and fit quality."""

    name: str
    file: str
    size_bytes: int
    load_kg: float
    duration_s: float
    n_joints: int
    n_kernels_q: int
    n_kernels_tau: int
    model_hash: str
    model_matches: bool | None = Field(description="made for the model the session runs (None: not known yet)")
    active: bool = Field(description="the CMP the live session runs")
    created_utc: str
    fit_rms_max_q_rad: float | None
    fit_rms_max_tau_nm: float | None


class CMPFileProblem(BaseModel):
    """A stored file that could not be read as a CMP."""

    name: str
    reason: str


class CMPListResponse(BaseModel):
    """The CMP files in the data folder."""

    cmps: list[CMPInfo]
    invalid: list[CMPFileProblem]


class CMPWeights(BaseModel):
    """Every learned parameter of a CMP (see app.cmp.primitive for the layout)."""

    dmp_w: list[list[float]]
    dmp_y0: list[float]
    dmp_g: list[float]
    dmp_tau_s: float
    dmp_alpha_z: float
    dmp_beta_z: float
    dmp_alpha_x: float
    torque_w: list[list[float]]
    torque_c: list[float]
    torque_h: list[float]


class CMPDetail(BaseModel):
    """A stored CMP: metadata, per-joint fit RMS and weights."""

    info: CMPInfo
    joint_names: list[str]
    fit_rms: dict[str, list[float]]
    meta: dict[str, Any]
    weights: CMPWeights


class CMPTrajectory(BaseModel):
    """A CMP sampled on a uniform grid: q_d(t) [rad] and tau_f(t) [Nm], one row per sample."""

    name: str
    dt_s: float
    joint_names: list[str]
    t_s: list[float]
    q_d: list[list[float]]
    tau_f: list[list[float]]


# -- models: runs ----------------------------------------------------------------------------------
class RunSummary(BaseModel):
    """One run log."""

    model_config = ConfigDict(extra="ignore")

    run_id: str
    started_utc: str | None = None
    stopped_utc: str | None = None
    decimation: int | None = None
    rows: int | None = None
    dropped_rows: int | None = None
    note: str | None = None
    load_kg: float | None = None
    model_hash: str | None = None
    csv_url: str = ""


class RunMeta(RunSummary):
    """One run log with its columns and any further metadata the recorder wrote."""

    model_config = ConfigDict(extra="allow")

    columns: list[str] = Field(default_factory=list)


class RunListResponse(BaseModel):
    """The run logs, newest first, and the one being recorded."""

    runs: list[RunSummary]
    recording: str | None


class RecordingRequest(RequestModel):
    """Start logging every ``decimation``-th tick (stops a recording already running)."""

    decimation: int = Field(default=10, ge=1, le=1000, strict=True)
    note: str = Field(default="", max_length=200)


class RecordingResponse(BaseModel):
    """The recording's run id, whether it is still recording, and its metadata."""

    run_id: str | None
    recording: bool
    meta: RunMeta | None


# -- helpers ---------------------------------------------------------------------------------------
class BodySizeLimit:
    """ASGI middleware: refuse request bodies above max_bytes with 413, before any route sees them."""

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await self._refuse(send, 400, "malformed Content-Length")
                    return
                if declared > self.max_bytes:
                    await self._refuse(send, 413, f"request body above {self.max_bytes} bytes")
                    return
        # read the (small) body completely, counting, then replay it to the app
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break  # the client went away; let the app see it
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._refuse(send, 413, f"request body above {self.max_bytes} bytes")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    @staticmethod
    async def _refuse(send: Send, status: int, detail: str) -> None:
        response = JSONResponse({"detail": detail}, status_code=status, headers={"Connection": "close"})
        await send({"type": "http.response.start", "status": status, "headers": response.raw_headers})
        await send({"type": "http.response.body", "body": response.body})


def status_for(exc: BimanualCmpError) -> int:
    """The HTTP status of one of our errors."""
    if isinstance(exc, UnknownNameError):
        return 404
    if isinstance(exc, InputError):
        return 400
    if isinstance(exc, StorageError | ModelMismatchError):
        return 409
    return 400


def finite(value: float) -> float:
    """A JSON-safe float (non-finite becomes 0; only used on values read from the simulation)."""
    v = float(value)
    return v if math.isfinite(v) else 0.0


def vec(a: np.ndarray) -> list[float]:
    """A 1-D array as a list of JSON-safe floats."""
    return [finite(v) for v in np.asarray(a, dtype=float).ravel()]


def variant_of(switches: Switches) -> str | None:
    """The name of the paper's variant these switches form, if any."""
    for name, sw in VARIANTS.items():
        if tuple(sw) == tuple(switches):
            return name
    return None


def switches_model(switches: Switches) -> SwitchesModel:
    return SwitchesModel(tau_rec=switches.tau_rec, tau_biman=switches.tau_biman, tau_vft=switches.tau_vft)


def gains_model(gains: Gains) -> GainsModel:
    return GainsModel(**asdict(gains))


def run_summary(meta: dict[str, Any], cls: type[RunSummary] = RunSummary) -> RunSummary:
    """Run metadata as a model, with the URL of its CSV."""
    run_id = str(meta.get("run_id", ""))
    return cls.model_validate({**meta, "csv_url": f"/api/runs/{run_id}/csv"})


def check_cmp_name(name: str) -> str:
    """Return name if it is a stored CMP's name as this program writes them, else InputError."""
    if not CMP_NAME_PATTERN.fullmatch(name):
        raise InputError(f"{name!r} is not a CMP name (expected e.g. cmp_6dof_2.50kg)")
    return name


def sanitize_issue(error: dict[str, Any]) -> ValidationIssue:
    """A pydantic/FastAPI error without its input (which may hold NaN, not valid JSON)."""
    loc = [p if isinstance(p, int) else str(p) for p in error.get("loc", ())]
    msg = str(error.get("msg", "invalid"))
    ctx = error.get("ctx")
    if error.get("type") == "json_invalid" and isinstance(ctx, dict) and "error" in ctx:
        msg = f"{msg}: {ctx['error']}"
    return ValidationIssue(loc=loc, msg=msg, type=str(error.get("type", "value_error")))


# -- the app ---------------------------------------------------------------------------------------
def create_app(state: ServerState, static_dir: Path) -> FastAPI:
    """The FastAPI application serving ``state`` and the landing page in ``static_dir``."""
    app = FastAPI(
        title="bimanual-cmp live demo",
        version=__version__,
        description="Two simulated KUKA LWR-4 arms under a bimanual Compliant-Movement-Primitive controller.",
        docs_url="/docs",
        redoc_url=None,
    )
    app.add_middleware(BodySizeLimit, max_bytes=MAX_BODY_BYTES)
    cmp_cache: dict[tuple[str, int, int], CMP] = {}  # (file, mtime_ns, size) -> CMP, per app

    # -- errors ------------------------------------------------------------------------------------
    async def domain_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, BimanualCmpError)
        return JSONResponse({"detail": str(exc)}, status_code=status_for(exc))

    async def validation_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        issues = [sanitize_issue(e) for e in exc.errors()]
        summary = "; ".join(f"{'.'.join(str(p) for p in i.loc)}: {i.msg}" for i in issues) or "invalid request"
        body = ValidationErrorResponse(detail=summary, errors=issues)
        return JSONResponse(body.model_dump(), status_code=422)

    async def unexpected_error(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": f"internal error ({type(exc).__name__}); see the server log"}, status_code=500)

    app.add_exception_handler(BimanualCmpError, domain_error)
    app.add_exception_handler(Exception, unexpected_error)
    app.add_exception_handler(RequestValidationError, validation_error)

    # -- session access ----------------------------------------------------------------------------
    def session() -> SessionAPI:
        """The live session, or 503 saying why there is none yet."""
        s = state.session
        if s is None:
            if state.status == "error":
                reason = f"the live session failed to start: {state.error}"
            else:
                reason = f"the live session is not ready: {state.status} ({state.learning_progress:.0%} learned)"
            raise HTTPException(status_code=503, detail=reason)
        if not s.running:
            raise HTTPException(status_code=503, detail="the control loop is not running")
        return s

    def submit(s: SessionAPI, *commands: Command) -> bool:
        """Queue commands and wait until a snapshot taken after them is published (True if it was)."""
        last = 0
        try:
            for cmd in commands:
                last = s.submit(cmd)
        except InputError as exc:  # the queue is full
            raise HTTPException(status_code=429, detail=str(exc)) from exc
        deadline = time.monotonic() + APPLY_TIMEOUT_S
        while time.monotonic() < deadline:
            snap = s.snapshot()
            if snap.commands_applied >= last and snap.tick > 0:  # the snapshot was taken after them
                return True
            time.sleep(0.001)
        return False

    def wait_for(s: SessionAPI, done: Callable[[Snapshot], bool]) -> bool:
        """Wait (up to APPLY_TIMEOUT_S) until a snapshot satisfies done."""
        deadline = time.monotonic() + APPLY_TIMEOUT_S
        while time.monotonic() < deadline:
            if done(s.snapshot()):
                return True
            time.sleep(0.001)
        return False

    def loop_summary(s: SessionAPI) -> dict[str, float]:
        for _ in range(3):  # the loop appends to the deques while we read them
            try:
                return s.stats.summary()
            except RuntimeError:
                continue
        return s.stats.summary()

    # -- pages -------------------------------------------------------------------------------------
    @app.get("/", include_in_schema=False)
    def landing_page() -> FileResponse:
        index = static_dir / "index.html"
        if not index.is_file():
            raise HTTPException(status_code=404, detail="the landing page is missing (static/index.html)")
        return FileResponse(index, media_type="text/html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=static_dir, check_dir=False), name="static")

    # -- health and state --------------------------------------------------------------------------
    @app.get("/api/health", response_model=HealthResponse, tags=["status"])
    def health() -> HealthResponse:
        """Status of the server (works while learning)."""
        s = state.session
        rate = finite(loop_summary(s)["rate_hz"]) if s is not None else None
        return HealthResponse(
            status=state.status,
            ready=s is not None and s.running,
            learning_progress=finite(state.learning_progress),
            error=state.error,
            viser_port=state.viser_port,
            scene_clients=state.scene_clients,
            loop_rate_hz=rate,
            version=__version__,
        )

    @app.get("/api/state", response_model=StateResponse, responses=SESSION_RESPONSES, tags=["status"])
    def get_state() -> StateResponse:
        """The latest snapshot of the simulation and the controller."""
        s = session()
        snap = s.snapshot()
        return StateResponse(
            tick=snap.tick,
            sim_t_s=finite(snap.sim_t_s),
            traj_t_s=finite(snap.traj_t_s),
            task_duration_s=finite(snap.task_duration_s),
            paused=snap.paused,
            playing=snap.playing,
            safety_stop=snap.safety_stop,
            switches=switches_model(snap.switches),
            variant=variant_of(snap.switches),
            vft_translation=snap.vft_translation,
            gains=gains_model(snap.gains),
            recording=snap.recording,
            e_abs_m=finite(snap.e_abs_m),
            e_rel_m=finite(snap.e_rel_m),
            e_rel_rot_rad=finite(snap.e_rel_rot_rad),
            applied_n=ArmVectors(left=vec(snap.applied_n[0]), right=vec(snap.applied_n[1])),
            estimated_n=ArmVectors(left=vec(snap.estimated_n[0]), right=vec(snap.estimated_n[1])),
            tcp_m=ArmVectors(left=vec(snap.tcp_m[0]), right=vec(snap.tcp_m[1])),
            joint_names=list(s.robot.joint_names),
            q=vec(snap.q),
            q_d=vec(snap.q_d),
            terms=JointTerms(**{name: vec(value) for name, value in snap.terms.items()}),
        )

    @app.get("/api/metrics", response_model=MetricsResponse, responses=SESSION_RESPONSES, tags=["status"])
    def get_metrics() -> MetricsResponse:
        """Errors, forces, loop timing and the last events (poll this at a few Hz)."""
        s = session()
        m = s.metrics()
        events = list(s.events)[-METRICS_EVENTS:]
        return MetricsResponse(
            sim_t_s=finite(m["sim_t_s"]),
            traj_t_s=finite(m["traj_t_s"]),
            e_abs_m=finite(m["e_abs_m"]),
            e_rel_m=finite(m["e_rel_m"]),
            e_rel_rot_rad=finite(m["e_rel_rot_rad"]),
            arms=list(ARMS),
            applied_n=[finite(v) for v in m["applied_n"]],
            estimated_n=[finite(v) for v in m["estimated_n"]],
            safety_stop=bool(m["safety_stop"]),
            paused=bool(m["paused"]),
            playing=bool(m["playing"]),
            recording=m["recording"],
            switches=switches_model(s.snapshot().switches),
            loop=LoopSummary(**{k: finite(v) for k, v in m["loop"].items()}),
            events=[SessionEvent(**e) for e in events],
        )

    @app.get("/api/history", response_model=HistoryResponse, responses=SESSION_RESPONSES, tags=["status"])
    def get_history() -> HistoryResponse:
        """The last ~20 s of errors, forces and terms at 50 Hz."""
        s = session()
        h = s.history()
        n = min(len(v) for v in h.values()) if h else 0  # the loop appends between our copies
        return HistoryResponse(
            arms=list(ARMS),
            t_s=[finite(v) for v in h["t_s"][:n]],
            e_abs_m=[finite(v) for v in h["e_abs_m"][:n]],
            e_rel_m=[finite(v) for v in h["e_rel_m"][:n]],
            applied_n=[[finite(x) for x in row] for row in h["applied_n"][:n]],
            estimated_n=[[finite(x) for x in row] for row in h["estimated_n"][:n]],
            terms_joint=s.robot.joint_names[s.history_joint],
            terms=[[finite(x) for x in row] for row in h["terms_joint"][:n]],
        )

    # -- commands ----------------------------------------------------------------------------------
    @app.post("/api/switches", response_model=SwitchesResponse, responses=SESSION_RESPONSES, tags=["control"])
    def post_switches(body: SwitchesRequest) -> SwitchesResponse:
        """Turn tau_rec / tau_biman / tau_vft on or off (from the next tick), or pick a variant."""
        s = session()
        if body.variant is not None:
            new = VARIANTS[body.variant]
        else:
            cur = s.snapshot().switches
            new = Switches(
                tau_rec=cur.tau_rec if body.tau_rec is None else body.tau_rec,
                tau_biman=cur.tau_biman if body.tau_biman is None else body.tau_biman,
                tau_vft=cur.tau_vft if body.tau_vft is None else body.tau_vft,
            )
        commands: list[Command] = [SetSwitches(new)]
        if body.vft_translation is not None:
            commands.append(SetTranslation(body.vft_translation))
        applied = submit(s, *commands)
        snap = s.snapshot()
        return SwitchesResponse(
            switches=switches_model(snap.switches),
            variant=variant_of(snap.switches),
            vft_translation=snap.vft_translation,
            applied=applied,
        )

    @app.get("/api/gains", response_model=GainsResponse, responses=SESSION_RESPONSES, tags=["control"])
    def get_gains() -> GainsResponse:
        """The gains in force."""
        return GainsResponse(gains=gains_model(session().snapshot().gains), applied=True)

    @app.post("/api/gains", response_model=GainsResponse, responses=SESSION_RESPONSES, tags=["control"])
    def post_gains(body: GainsUpdate) -> GainsResponse:
        """Change any of the gains; the new set is validated as a whole (400 with the reason)."""
        s = session()
        changes = {k: v for k, v in body.model_dump().items() if v is not None}
        if not changes:
            raise InputError(f"give at least one gain: {', '.join(f.name for f in fields(Gains))}")
        new = replace(s.snapshot().gains, **changes)  # Gains.__post_init__ checks every value
        applied = submit(s, SetGains(new))
        return GainsResponse(gains=gains_model(s.snapshot().gains), applied=applied)

    @app.post("/api/control", response_model=ControlResponse, responses=SESSION_RESPONSES, tags=["control"])
    def post_control(body: ControlRequest) -> ControlResponse:
        """pause / resume the simulation, reset it, play / stop the trajectory."""
        s = session()
        commands: dict[str, Command] = {
            "pause": Pause(True),
            "resume": Pause(False),
            "reset": Reset(),
            "play": PlayTrajectory(True),
            "stop": PlayTrajectory(False),
        }
        applied = submit(s, commands[body.action])
        snap = s.snapshot()
        return ControlResponse(
            action=body.action,
            paused=snap.paused,
            playing=snap.playing,
            sim_t_s=finite(snap.sim_t_s),
            traj_t_s=finite(snap.traj_t_s),
            applied=applied,
        )

    @app.post("/api/push", response_model=PushResponse, responses=SESSION_RESPONSES, tags=["control"])
    def post_push(body: PushRequest) -> PushResponse:
        """A scripted push on one arm, starting start_s after now (replaces a scripted push in progress)."""
        s = session()
        profile = PushProfile(body.arm, body.direction, body.peak_n, body.start_s, body.duration_s)
        t_now = s.snapshot().sim_t_s
        applied = submit(s, ScriptedPush(profile))
        return PushResponse(
            arm=profile.arm,
            direction=vec(profile.unit()),
            peak_n=profile.peak_n,
            start_s=profile.start_s,
            duration_s=profile.duration_s,
            sim_t_s=finite(t_now),
            applied=applied,
        )

    # -- CMPs --------------------------------------------------------------------------------------
    def cmp_path(name: str) -> Path:
        return state.data_dir / f"{check_cmp_name(name)}.npz"

    def load_cmp(path: Path) -> CMP:
        st = path.stat()
        key = (path.name, st.st_mtime_ns, st.st_size)
        cached = cmp_cache.get(key)
        if cached is None:
            cached = CMP.load(path)
            for old in [k for k in cmp_cache if k[0] == path.name]:
                del cmp_cache[old]
            cmp_cache[key] = cached
        return cached

    def cmp_info(name: str, path: Path, cmp: CMP) -> CMPInfo:
        s = state.session
        rms_q = cmp.fit_rms.get("q_rad")
        rms_tau = cmp.fit_rms.get("tau_nm")
        return CMPInfo(
            name=name,
            file=path.name,
            size_bytes=path.stat().st_size,
            load_kg=cmp.load_kg,
            duration_s=cmp.duration_s,
            n_joints=cmp.n_joints,
            n_kernels_q=cmp.n_kernels_q,
            n_kernels_tau=cmp.n_kernels_tau,
            model_hash=cmp.model_hash,
            model_matches=None if s is None else cmp.model_hash == s.robot.model_hash,
            active=state.extra.get("cmp_file") == path.name,
            created_utc=cmp.created_utc,
            fit_rms_max_q_rad=max(rms_q) if rms_q else None,
            fit_rms_max_tau_nm=max(rms_tau) if rms_tau else None,
        )

    def known_cmps() -> list[str]:
        return sorted(p.stem for p in state.data_dir.glob("cmp_*.npz") if CMP_NAME_PATTERN.fullmatch(p.stem))

    def stored_cmp(name: str) -> tuple[Path, CMP]:
        path = cmp_path(name)
        if not path.is_file():
            raise UnknownNameError("CMP", name, known_cmps())
        return path, load_cmp(path)

    @app.get("/api/cmps", response_model=CMPListResponse, tags=["cmps"])
    def list_cmps() -> CMPListResponse:
        """The stored CMPs in the data folder (files that cannot be read are listed with the reason)."""
        cmps, invalid = [], []
        for name in known_cmps():
            path = state.data_dir / f"{name}.npz"
            try:
                cmps.append(cmp_info(name, path, load_cmp(path)))
            except (BimanualCmpError, OSError) as exc:
                invalid.append(CMPFileProblem(name=name, reason=str(exc)))
        return CMPListResponse(cmps=cmps, invalid=invalid)

    @app.get("/api/cmps/{name}", response_model=CMPDetail, responses=ERROR_RESPONSES, tags=["cmps"])
    def get_cmp(name: CmpName) -> CMPDetail:
        """One stored CMP with its weights."""
        path, cmp = stored_cmp(name)
        d = cmp.dmp
        return CMPDetail(
            info=cmp_info(name, path, cmp),
            joint_names=list(cmp.joint_names),
            fit_rms=cmp.fit_rms,
            meta=cmp.meta,
            weights=CMPWeights(
                dmp_w=d.w.tolist(),
                dmp_y0=d.y0.tolist(),
                dmp_g=d.g.tolist(),
                dmp_tau_s=d.tau_s,
                dmp_alpha_z=d.alpha_z,
                dmp_beta_z=d.beta_z,
                dmp_alpha_x=d.alpha_x,
                torque_w=cmp.torque_w.tolist(),
                torque_c=cmp.torque_c.tolist(),
                torque_h=cmp.torque_h.tolist(),
            ),
        )

    @app.get("/api/cmps/{name}/trajectory", response_model=CMPTrajectory, responses=ERROR_RESPONSES, tags=["cmps"])
    def get_cmp_trajectory(
        name: CmpName,
        dt_s: Annotated[float, Query(ge=0.01, le=10.0, allow_inf_nan=False, description="sample step [s]")] = 0.05,
    ) -> CMPTrajectory:
        """A stored CMP sampled every dt_s: t, q_d(t), tau_f(t)."""
        _, cmp = stored_cmp(name)
        table = cmp.tabulate(min(dt_s, cmp.duration_s))
        return CMPTrajectory(
            name=name,
            dt_s=dt_s,
            joint_names=list(cmp.joint_names),
            t_s=table.t_s.tolist(),
            q_d=table.q_d.tolist(),
            tau_f=table.tau_f.tolist(),
        )

    # -- runs --------------------------------------------------------------------------------------
    def run_meta(run_id: str) -> RunMeta:
        """A run's metadata: 400 for a malformed id, 404 for an unknown one, 409 for an unreadable file."""
        try:
            meta = state.runs.meta(check_run_id(run_id))
        except BimanualCmpError:
            raise
        except (OSError, ValueError) as exc:  # corrupt JSON, unreadable file
            raise StorageError(f"the metadata of {run_id} cannot be read: {exc}") from exc
        model = run_summary(meta, RunMeta)
        assert isinstance(model, RunMeta)
        return model

    @app.get("/api/runs", response_model=RunListResponse, tags=["runs"])
    def list_runs() -> RunListResponse:
        """The recorded runs, newest first."""
        s = state.session
        runs = [run_summary(m) for m in state.runs.list() if isinstance(m, dict) and "run_id" in m]
        return RunListResponse(runs=runs, recording=s.snapshot().recording if s is not None else None)

    @app.post("/api/runs/start", response_model=RecordingResponse, responses=SESSION_RESPONSES, tags=["runs"])
    def start_run(body: RecordingRequest) -> RecordingResponse:
        """Start recording a run log (a recording in progress is finished first)."""
        s = session()
        before = s.snapshot().recording
        submit(s, StartRecording(body.decimation, body.note))
        wait_for(s, lambda snap: snap.recording is not None and snap.recording != before)
        run_id = s.snapshot().recording
        if run_id is None or run_id == before:
            errors = [e["message"] for e in list(s.events) if e.get("kind") == "command_error"]
            reason = errors[-1] if errors else "no reason reported"
            raise HTTPException(status_code=503, detail=f"the recording did not start: {reason}")
        meta = run_meta(run_id)
        return RecordingResponse(run_id=run_id, recording=True, meta=meta)

    @app.post("/api/runs/stop", response_model=RecordingResponse, responses=SESSION_RESPONSES, tags=["runs"])
    def stop_run() -> RecordingResponse:
        """Finish the recording in progress (nothing happens if there is none)."""
        s = session()
        run_id = s.snapshot().recording
        if run_id is None:
            return RecordingResponse(run_id=None, recording=False, meta=None)
        submit(s, StopRecording())
        wait_for(s, lambda snap: snap.recording != run_id)
        # the loop hands the file to its writer thread; answer once the writer has completed it
        deadline = time.monotonic() + APPLY_TIMEOUT_S
        while time.monotonic() < deadline and not state.runs.meta(run_id).get("stopped_utc"):
            time.sleep(0.005)
        meta = run_meta(run_id)
        return RecordingResponse(run_id=run_id, recording=s.snapshot().recording == run_id, meta=meta)

    @app.get(
        "/api/runs/{run_id}",
        response_model=RunMeta,
        responses={**ERROR_RESPONSES, 404: {"model": ErrorResponse}},
        tags=["runs"],
    )
    def get_run(run_id: RunId) -> RunMeta:
        """A run's metadata (columns, rows, decimation, note, ...)."""
        return run_meta(run_id)

    @app.get(
        "/api/runs/{run_id}/csv",
        response_class=Response,
        responses={
            200: {"content": {"text/csv": {}}, "description": "the log up to its last complete line"},
            **ERROR_RESPONSES,
            404: {"model": ErrorResponse},
        },
        tags=["runs"],
    )
    def get_run_csv(run_id: RunId) -> Response:
        """Download a run log as CSV (one header line, then one line per recorded tick)."""
        run_meta(run_id)  # 400 / 404 / 409 before any file is opened
        try:
            data = state.runs.complete_csv_bytes(run_id)
        except OSError as exc:  # metadata without its CSV (deleted by hand)
            raise StorageError(f"the log of {run_id} cannot be read: {exc.strerror or exc}") from exc
        return Response(
            content=data,
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{run_id}.csv"', "Cache-Control": "no-store"},
        )

    return app
