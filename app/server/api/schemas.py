"""Request and response models of the HTTP API (pydantic).

Request bodies are strict: unknown fields, NaN/inf, ``true`` for a number and ``"25"`` for a number
are refused (422). The gain models are derived from app.control.Gains and its GAIN_LIMITS, the
variant and translation names from VARIANTS and VFT_TRANSLATIONS: each is written once.
"""

from __future__ import annotations

from dataclasses import fields
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    create_model,
    field_validator,
    model_validator,
)

from app.control import GAIN_LIMITS, TERM_HELP, VARIANTS, VFT_TRANSLATIONS, Gains, VftTranslation
from app.control.config import ExpectedTorque
from app.robot import ARMS, MAX_LOAD_KG
from app.server.columns import DEFAULT_DECIMATION
from app.server.compare import MAX_RIGS
from app.server.runlog import MAX_NOTE_CHARS, RUN_ID_PATTERN
from app.server.security import MAX_BODY_BYTES
from app.sim import MAX_PUSH_START_S, PushProfile

#: Bounds that keep request numbers physical (PushProfile checks the rest with its own messages).
MAX_DIRECTION_COMPONENT = 1e6

if TYPE_CHECKING:
    VariantName = str
    ArmName = str
else:
    VariantName = Literal[tuple(VARIANTS)]
    ArmName = Literal[ARMS]
#: The experiment's push defaults (the API's start is relative to now, so it defaults to 0).
PUSH_DEFAULTS = PushProfile()
RunIdText = Annotated[StrictStr, Field(max_length=64, pattern=RUN_ID_PATTERN.pattern, description="a run id")]


# -- models: common --------------------------------------------------------------------------------
class RequestModel(BaseModel):
    """Base of request bodies: unknown fields and NaN/inf are refused; fields are Strict* types (no coercion)."""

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
    """Whether the server is up and what it is doing; ``ready`` comes from the time since the last tick."""

    status: Literal["starting", "learning", "running", "stalled", "restarting", "error"]
    ready: bool = Field(description="the control loop ticked within the last 0.5 s and accepts commands")
    reason: str | None = Field(description="why it is not ready")
    loop: str = Field(description="the loop: absent, starting, running, stalled, dead, restarting or failed")
    last_tick_age_s: float | None = Field(description="seconds since the loop's last tick")
    loop_restarts: int = Field(description="how often the loop process was restarted")
    learning_progress: float = Field(description="0..1 while the CMP is learned")
    error: str | None
    scene_url: str | None = Field(description="address of the 3D scene (on this server's port), None without it")
    viser_port: int | None = Field(description="internal (loopback) port of the scene server; use scene_url")
    scene_clients: int
    loop_rate_hz: float | None = Field(description="measured rate of the control loop over its last ~2 s")
    version: str


class SwitchesModel(BaseModel):
    """Which feed-forward terms of tau_ff are on."""

    tau_rec: bool
    tau_biman: bool
    tau_vft: bool
    tau_hold: bool = Field(False, description=TERM_HELP["tau_hold"])


def _gain_field(name: str, optional: bool) -> Any:
    lo, hi = GAIN_LIMITS[name].low, GAIN_LIMITS[name].high
    kind = StrictFloat | None if optional else float
    return (kind, Field(None if optional else ..., ge=lo, le=hi, description=f"[{lo:g}, {hi:g}]"))


if TYPE_CHECKING:  # the models are made from Gains' fields at import; mypy sees their bases
    GainsModel = BaseModel
else:
    #: All gains of the controller (SI units; the fields and limits of app.control.Gains).
    GainsModel = create_model(
        "GainsModel",
        __doc__="All gains of the controller (SI units; see app.control.Gains and GAIN_LIMITS).",
        **{f.name: _gain_field(f.name, False) for f in fields(Gains)},
    )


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


class ArmLoads(BaseModel):
    """A payload per arm [kg]."""

    left: float
    right: float


class PaperErrors(BaseModel):
    """The paper's Table I for one variant (errors at the maximum perturbation); null where it has "/"."""

    abs_error_m: float | None
    rel_error_m: float | None
    perturbation_n: float | None


class LastPush(BaseModel):
    """The largest errors of one rig during the last push (from its first force until 1 s after its last)."""

    pushes: int = Field(description="pushes seen since the start; 0: these are all 0")
    e_abs_max_m: float
    e_rel_max_m: float
    hand_distance_error_max_m: float = Field(description="the largest |hands' distance - desired distance|")
    applied_max_n: float = Field(description="the largest true force on one arm")


class RigModel(BaseModel):
    """One rig of compare mode (the main rig first; its values are also the top-level fields)."""

    name: str
    variant: str | None = Field(description="the paper's variant its switches form, if any")
    e_abs_m: float
    e_rel_m: float
    e_rel_rot_rad: float
    hand_distance_error_m: float = Field(description="|p_2 - p_1| - |p_reld| (> 0: the hands are farther apart)")
    applied_n: ArmVectors = Field(description="true external force on each arm [N] (the same on every rig)")
    estimated_n: ArmVectors
    tcp_m: ArmVectors
    safety_stop: bool
    last_push: LastPush
    paper: PaperErrors | None = Field(description="the paper's Table I for this variant (null: not in it)")


class RigHistory(BaseModel):
    """One rig's plot rows (compare mode)."""

    name: str
    variant: str
    t_s: list[float]
    e_abs_m: list[float]
    e_rel_m: list[float]
    hand_distance_error_m: list[float]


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
    load_kg: ArmLoads = Field(description="the plant's payload per arm [kg] (the controller is not told)")
    cmp: str = Field(description="the name of the CMP the loop runs")
    rigs: list[RigModel] = Field(
        default_factory=list, description="compare mode (serve --compare): every rig, the main one first; else empty"
    )


class LoopSummary(BaseModel):
    """Timing of the control loop, measured in it."""

    rate_hz: float
    lag_p50_ms: float
    lag_p99_ms: float
    tick_p50_us: float = Field(description="the median tick's wall time [us], waits for the processor included")
    tick_p99_us: float
    tick_cpu_p50_us: float = Field(
        0.0, description="the median tick's CPU time in the loop's thread [us]: its own cost (every 7th tick timed)"
    )
    overruns: float
    ticks: float


class SessionEvent(BaseModel):
    """Something the session reported (safety stop, reset, recording, refused command...)."""

    seq: int = Field(description="numbered from 1; GET /api/events?after=seq returns the later ones")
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
    variant: str | None = Field(None, description="the paper's variant the switches form (none: custom switches)")
    loop: LoopSummary
    events: list[SessionEvent]
    rigs: list[RigModel] = Field(default_factory=list, description="compare mode: every rig, the main one first")


class EventsResponse(BaseModel):
    """The events numbered above ``after`` that are still kept (oldest first), and the last number."""

    events: list[SessionEvent]
    last_seq: int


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
    rigs: list[RigHistory] = Field(default_factory=list, description="compare mode: every rig's errors")


# -- models: commands ------------------------------------------------------------------------------
class SwitchesRequest(RequestModel):
    """Either a variant of the paper, or any of the switches (the others keep their value); a variant sets the
    paper's three terms and leaves tau_hold, the orientation hold (not in the paper), as it is."""

    variant: VariantName | None = None
    tau_rec: StrictBool | None = None
    tau_biman: StrictBool | None = None
    tau_vft: StrictBool | None = None
    tau_hold: StrictBool | None = Field(None, description=TERM_HELP["tau_hold"])
    vft_translation: VftTranslation | None = Field(
        None, description=f"what tau_vft copies: one of {', '.join(VFT_TRANSLATIONS)} (force is the paper's)"
    )
    expected_torque: ExpectedTorque | None = Field(
        None,
        description="the expected torque the perturbation is estimated against: 'posture' (default) re-expresses "
        "the learned load torque at the actual posture; 'recorded' is the paper's f_dyn + tau_rec",
    )

    @model_validator(mode="after")
    def one_form(self) -> SwitchesRequest:
        booleans = (self.tau_rec, self.tau_biman, self.tau_vft)  # a variant sets these; tau_hold goes with either
        if self.variant is not None and any(b is not None for b in booleans):
            raise ValueError("give either a variant or switches, not both")
        options = (self.tau_hold, self.vft_translation, self.expected_torque)
        if self.variant is None and all(b is None for b in (*booleans, *options)):
            raise ValueError(
                "give a variant, vft_translation, or at least one of tau_rec, tau_biman, tau_vft, tau_hold"
            )
        return self


class SwitchesResponse(BaseModel):
    """The switches now in force."""

    switches: SwitchesModel
    variant: str | None
    vft_translation: str
    expected_torque: str = Field("posture", description="how the expected torque models the load")
    applied: bool = Field(description="the loop applied the change before this response")
    queued: bool = Field(default=False, description="the loop is behind: the change waits in its queue (202)")


if TYPE_CHECKING:
    GainsUpdate = RequestModel
else:
    #: Any subset of the gains; the others keep their value. Each within GAIN_LIMITS (422 otherwise).
    GainsUpdate = create_model(
        "GainsUpdate",
        __base__=RequestModel,
        __doc__="Any subset of the gains; the others keep their value (limits: app.control.GAIN_LIMITS).",
        **{f.name: _gain_field(f.name, True) for f in fields(Gains)},
    )


class GainsResponse(BaseModel):
    """The gains now in force."""

    gains: GainsModel
    applied: bool
    queued: bool = Field(default=False, description="the loop is behind: the change waits in its queue (202)")


ControlAction = Literal["pause", "resume", "reset", "play", "stop", "step", "restart", "compare"]
#: The longest compare list a request may carry (MAX_RIGS names and their commas fit easily).
MAX_COMPARE_CHARS = 200


class ControlRequest(RequestModel):
    """pause/resume the simulation, reset it to the start of the task (the trajectory plays), play/stop
    the trajectory, step one control tick while paused, restart a control loop that failed; compare
    switches compare mode (``compare``: the rigs' variants, blank for one rig)."""

    action: ControlAction
    compare: StrictStr | None = Field(
        None,
        max_length=MAX_COMPARE_CHARS,
        description=f"with action compare only: a comma-separated list of up to {MAX_RIGS} variants "
        f"({', '.join(VARIANTS)}), one rig each, the main rig first, as serve --compare takes it; "
        "blank: one rig (out of compare mode). The loop starts them anew, from the start of the task.",
    )

    @model_validator(mode="after")
    def compare_with_its_action(self) -> ControlRequest:
        if (self.action == "compare") != (self.compare is not None):
            raise ValueError('compare goes with action "compare" (and that action needs it; blank: one rig)')
        return self


class RigName(BaseModel):
    """A rig of compare mode by name and variant."""

    name: str
    variant: str | None = Field(description="the paper's variant its switches form (null: a mix that is none)")


class ControlResponse(BaseModel):
    """The loop's run state after the action."""

    action: ControlAction
    paused: bool
    playing: bool
    sim_t_s: float
    traj_t_s: float
    applied: bool
    queued: bool = Field(default=False, description="the loop is behind: the change waits in its queue (202)")
    rigs: list[RigName] = Field(
        default_factory=list, description="compare mode's rigs now, the main one first; empty: one rig"
    )
    stopped_recording: str | None = Field(
        None, description="action compare: the recording the switch stopped (its log is complete), if any"
    )


class PushRequest(RequestModel):
    """A scripted push F(t) = peak sin^2(pi (t - start) / duration), as in ``python -m app experiment``."""

    arm: ArmName = PUSH_DEFAULTS.arm
    direction: tuple[StrictFloat, StrictFloat, StrictFloat] = Field(
        default=PUSH_DEFAULTS.direction, description="world direction, normalised by the server"
    )
    peak_n: StrictFloat = Field(default=PUSH_DEFAULTS.peak_n, description="peak force [N]")
    start_s: StrictFloat = Field(default=0.0, ge=0.0, le=MAX_PUSH_START_S, description="delay from now [s]")
    duration_s: StrictFloat = Field(default=PUSH_DEFAULTS.duration_s, description="length of the bump [s]")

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
    queued: bool = Field(default=False, description="the loop is behind: the change waits in its queue (202)")


class LoadRequest(RequestModel):
    """The plant's payload on one or both arms (the controller is not told; pick a CMP for that load)."""

    arm: Literal["left", "right", "both"]
    kg: StrictFloat = Field(ge=0.0, le=MAX_LOAD_KG, description="payload mass [kg]")


class LoadResponse(BaseModel):
    """The payload per arm after the change."""

    load_kg: ArmLoads
    applied: bool
    queued: bool = Field(default=False, description="the loop is behind: the change waits in its queue (202)")


class CmpRequest(RequestModel):
    """Run a stored CMP (a name from GET /api/cmps); the arms restart at its start and play it."""

    name: str = Field(min_length=1, max_length=64)


class CmpResponse(BaseModel):
    """The CMP the loop runs after the change."""

    cmp: str
    applied: bool
    queued: bool = Field(default=False, description="the loop is behind: the change waits in its queue (202)")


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
    """One run log (see app.server.runlog for what each field means)."""

    model_config = ConfigDict(extra="ignore")

    run_id: str
    status: str | None = Field(None, description="recording, stopped, capped, error or interrupted")
    started_utc: str | None = None
    stopped_utc: str | None = None
    decimation: int | None = None
    rows: int | None = Field(None, description="rows written to the CSV")
    dropped_rows: int | None = Field(None, description="rows the writer could not take")
    bytes: int | None = None
    ended: str | None = Field(None, description="why it ended (stopped, a cap, a write error, a dead loop)")
    error: str | None = None
    note: str | None = None
    load_kg: float | None = None
    model_hash: str | None = None
    csv_url: str = ""
    mcap_url: str = Field("", description="the run as MCAP, for Foxglove")
    figure_url: str = Field("", description="a PNG figure of the run")


class ColumnInfo(BaseModel):
    """One CSV column of a run log (app.server.columns)."""

    name: str
    unit: str = Field(description='SI unit; "1" for flags, counts and ratios; "" if the log predates units')
    description: str


class RunMeta(RunSummary):
    """One run log with its columns and any further metadata the recorder wrote."""

    model_config = ConfigDict(extra="allow")

    columns: list[ColumnInfo] = Field(default_factory=list, description="every CSV column, in order")

    @field_validator("columns", mode="before")
    @classmethod
    def bare_names(cls, value: Any) -> Any:
        """Logs written before columns had units list bare names."""
        if isinstance(value, list):
            return [{"name": c, "unit": "", "description": ""} if isinstance(c, str) else c for c in value]
        return value


class BrokenRunFile(BaseModel):
    """A run-metadata file that cannot be read (it is not served)."""

    name: str
    reason: str


class RunListResponse(BaseModel):
    """The run logs, newest first, the one being recorded, and metadata files that are broken."""

    runs: list[RunSummary]
    recording: str | None
    broken: list[BrokenRunFile]


class RecordingRequest(RequestModel):
    """Start logging every ``decimation``-th tick. One recording at a time: 409 while one is open."""

    decimation: StrictInt = Field(default=DEFAULT_DECIMATION, ge=1, le=1000)
    note: StrictStr = Field(default="", max_length=MAX_NOTE_CHARS)


class StopRequest(RequestModel):
    """Which recording to stop: the run id that POST /api/runs/start returned."""

    run_id: RunIdText


class RecordingResponse(BaseModel):
    """The recording's run id, whether it is still recording, and its metadata."""

    run_id: str
    recording: bool
    meta: RunMeta | None
