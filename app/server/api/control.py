"""Routes tagged ``control``: switches, gains, pause/reset/play/step/restart, compare mode, scripted
pushes, the payload and the running CMP. Commands are taken while the loop lives, even while it stalls:
then they wait in its queue and the answer is 202 with ``queued: true``.

Compare mode is switched by :func:`switch_compare`, the one path for ``POST /api/control {"action":
"compare", "compare": "rec,biman,entire"}`` and the scene panel: the list is checked by
app.server.compare.parse_compare_choice (400 with the reason, nothing changes), and the supervised loop
process replaces its session by one with the new rigs (app.server.remote.SessionProcess.switch_compare:
milliseconds, no new process). What is kept: the
CMP running, the gains, what tau_vft copies, the expected torque, tau_hold, the payload per arm, and the
main rig's switches going back to one rig (in compare mode the main rig runs the list's first variant).
What is not: the rigs restart at the start of the task, playing and not paused, with no drag or push
(a reset); a recording in progress is stopped first, its log complete (``stopped_recording``).
"""

from __future__ import annotations

import time
from dataclasses import fields, replace
from typing import Any, NamedTuple, cast

from fastapi import APIRouter, HTTPException, Request, Response

from app.control import VARIANTS, ControllerConfig, Gains, Switches, VftTranslation, reference_from_cmp, variant_of
from app.control.config import ExpectedTorque
from app.errors import BimanualCmpError, InputError, ModelMismatchError
from app.server.api.cmps import cache_of, stored_cmp
from app.server.api.common import (
    CommandSession,
    Session,
    State,
    commanded_session,
    finite,
    gains_model,
    live_session,
    submit,
    switches_model,
    vec,
)
from app.server.api.schemas import (
    SESSION_RESPONSES,
    ArmLoads,
    CmpRequest,
    CmpResponse,
    ControlRequest,
    ControlResponse,
    ErrorResponse,
    GainsResponse,
    GainsUpdate,
    LoadRequest,
    LoadResponse,
    PushRequest,
    PushResponse,
    RigName,
    SwitchesRequest,
    SwitchesResponse,
)
from app.server.compare import RigSpec, describe_rigs, parse_compare_choice
from app.server.protocol import (
    Command,
    Pause,
    PlayTrajectory,
    Reset,
    ScriptedPush,
    SetCmp,
    SetExpectedTorque,
    SetGains,
    SetLoad,
    SetSwitches,
    SetTranslation,
    StepTick,
)
from app.server.remote import SessionProcess
from app.server.state import ServerState
from app.sim import PushProfile

router = APIRouter(prefix="/api", tags=["control"], responses=SESSION_RESPONSES)

#: What each /api/control action sends to the loop.
CONTROL_COMMANDS: dict[str, Command] = {
    "pause": Pause(True),
    "resume": Pause(False),
    "reset": Reset(),
    "play": PlayTrajectory(True),
    "stop": PlayTrajectory(False),
    "step": StepTick(),
}
#: A command answered while the loop stalls.
QUEUED_RESPONSES: dict[int | str, dict[str, Any]] = {
    202: {"description": "the loop is behind: the command is queued and applied when it catches up (queued: true)"}
}
#: Seconds POST /api/control restart waits for the restarted loop to tick (a restart loads the CMP).
RESTART_WAIT_S = 60.0


def queued(response: Response, applied: bool) -> bool:
    """A command the loop has not applied yet (it stalls) is answered 202: queued, applied when it catches up."""
    if not applied:
        response.status_code = 202
    return not applied


@router.post("/switches", response_model=SwitchesResponse, responses=QUEUED_RESPONSES)
def post_switches(s: CommandSession, body: SwitchesRequest, response: Response) -> SwitchesResponse:
    """Turn tau_rec / tau_biman / tau_vft / tau_hold on or off (from the next tick), or pick a variant."""
    cur = s.snapshot().switches
    if body.variant is not None:
        new = VARIANTS[body.variant]._replace(tau_hold=cur.tau_hold if body.tau_hold is None else body.tau_hold)
    else:
        new = Switches(
            **{n: getattr(cur, n) if getattr(body, n) is None else getattr(body, n) for n in Switches._fields}
        )
    commands: list[Command] = [SetSwitches(new)]
    if body.vft_translation is not None:
        commands.append(SetTranslation(body.vft_translation))
    if body.expected_torque is not None:
        commands.append(SetExpectedTorque(body.expected_torque))
    applied = submit(s, *commands)
    snap = s.snapshot()
    return SwitchesResponse(
        switches=switches_model(snap.switches),
        variant=variant_of(snap.switches),
        vft_translation=snap.vft_translation,
        expected_torque=snap.expected_torque,
        applied=applied,
        queued=queued(response, applied),
    )


@router.get("/gains", response_model=GainsResponse)
def get_gains(s: Session) -> GainsResponse:
    """The gains in force."""
    return GainsResponse(gains=gains_model(s.snapshot().gains), applied=True)


@router.post("/gains", response_model=GainsResponse, responses=QUEUED_RESPONSES)
def post_gains(s: CommandSession, body: GainsUpdate, response: Response) -> GainsResponse:
    """Change any of the gains (each within its limits, see the schema); the others keep their value."""
    changes = {k: v for k, v in body.model_dump().items() if v is not None}
    if not changes:
        raise InputError(f"give at least one gain: {', '.join(f.name for f in fields(Gains))}")
    new = replace(s.snapshot().gains, **changes)  # Gains.__post_init__ checks every value
    applied = submit(s, SetGains(new))
    return GainsResponse(gains=gains_model(s.snapshot().gains), applied=applied, queued=queued(response, applied))


class CompareSwitched(NamedTuple):
    """What a switch of compare mode did: the rigs now (the main one first; empty: one rig), the
    recording it stopped (None: there was none), and whether the loop restarted (False: it already ran
    those rigs)."""

    rigs: tuple[RigSpec, ...]
    stopped_recording: str | None
    restarted: bool

    def describe(self) -> str:
        stopped = ""
        if self.stopped_recording:
            stopped = f"; recording {self.stopped_recording} stopped (its log is complete)"
        now = "now runs" if self.restarted else "already ran"
        return f"the loop {now} {describe_rigs(self.rigs)}{stopped}"


def switch_compare(state: ServerState, text: str) -> CompareSwitched:
    """Switch compare mode to the rigs of a compare list (blank: one rig); see the module docstring.

    Waits until the restarted loop ticks (RESTART_WAIT_S at most).

    Raises:
        HTTPException: 400 a list parse_compare_choice refuses (nothing changes); 409 a loop run
            in-process (its rigs are chosen at its start) or a switch already under way; 503 no loop
            runs, or the restarted one does not tick in time (the reason).
    """
    try:
        specs = parse_compare_choice(text)
    except BimanualCmpError as exc:
        raise HTTPException(status_code=400, detail=str(exc)) from exc
    s = live_session(state)
    if not isinstance(s, SessionProcess):
        raise HTTPException(
            status_code=409,
            detail="this server's loop runs in-process, its rigs chosen when it started; compare mode is "
            "switched live only with the supervised loop process of python -m app serve",
        )
    snap = s.snapshot()
    if specs == s.compare:
        return CompareSwitched(specs, None, False)
    config = ControllerConfig(
        gains=snap.gains,
        switches=snap.switches,
        expected_torque=cast(ExpectedTorque, snap.expected_torque),
        vft_translation=cast(VftTranslation, snap.vft_translation),
    )
    try:
        published = s.switch_compare(specs, config, snap.load_kg, RESTART_WAIT_S)
    except InputError as exc:  # another switch is under way
        raise HTTPException(status_code=409, detail=str(exc)) from exc
    except RuntimeError as exc:  # no loop runs to be switched
        raise HTTPException(status_code=503, detail=str(exc)) from exc
    deadline = time.monotonic() + RESTART_WAIT_S
    while published and not s.health().ready and time.monotonic() < deadline:
        time.sleep(0.05)
    live_session(state)  # 503 with the reason if the new loop does not tick
    return CompareSwitched(specs, snap.recording, True)


@router.post("/control", response_model=ControlResponse, responses=QUEUED_RESPONSES)
def post_control(state: State, body: ControlRequest, response: Response) -> ControlResponse:
    """pause / resume the simulation, reset it (the trajectory plays from the start), play / stop the
    trajectory, step one control tick while paused; restart recovers a control loop that failed (or
    restarts a running one), without restarting the server, and answers once it ticks again; compare
    switches compare mode (the loop starts anew with the rigs of ``compare``, blank: one rig) and answers
    once the new rigs tick, with their list in ``rigs`` (400: a list that is refused, nothing changes;
    409: a switch under way, or a loop run in-process)."""
    stopped: str | None = None
    if body.action == "restart":
        session = state.session
        if session is None:
            raise HTTPException(status_code=503, detail="there is no live session to restart (see /api/health)")
        session.restart()
        deadline = time.monotonic() + RESTART_WAIT_S
        while not session.health().ready and time.monotonic() < deadline:
            time.sleep(0.05)
        s = live_session(state)  # 503 with the reason if it still does not tick
        applied = True
    elif body.action == "compare":
        stopped = switch_compare(state, body.compare or "").stopped_recording
        s, applied = live_session(state), True
    else:
        s = commanded_session(state)
        applied = submit(s, CONTROL_COMMANDS[body.action])
    snap = s.snapshot()
    return ControlResponse(
        action=body.action,
        paused=snap.paused,
        playing=snap.playing,
        sim_t_s=finite(snap.sim_t_s),
        traj_t_s=finite(snap.traj_t_s),
        applied=applied,
        queued=queued(response, applied),
        rigs=[RigName(name=r.name, variant=r.variant) for r in snap.rigs],
        stopped_recording=stopped,
    )


@router.post("/push", response_model=PushResponse, responses=QUEUED_RESPONSES)
def post_push(s: CommandSession, body: PushRequest, response: Response) -> PushResponse:
    """A scripted push on one arm, starting start_s after now (replaces a scripted push in progress)."""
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
        queued=queued(response, applied),
    )


@router.post("/load", response_model=LoadResponse, responses=QUEUED_RESPONSES)
def post_load(s: CommandSession, body: LoadRequest, response: Response) -> LoadResponse:
    """Change the plant's payload on one or both arms; the controller is not told (its CMP stays)."""
    applied = submit(s, SetLoad(body.arm, body.kg))
    left, right = s.snapshot().load_kg
    return LoadResponse(
        load_kg=ArmLoads(left=finite(left), right=finite(right)), applied=applied, queued=queued(response, applied)
    )


@router.post("/cmp", response_model=CmpResponse, responses={**QUEUED_RESPONSES, 404: {"model": ErrorResponse}})
def post_cmp(state: State, request: Request, body: CmpRequest, response: Response) -> CmpResponse:
    """Run a stored CMP: its reference is built here (never in the loop), the loop swaps it in and
    restarts the arms at its start, playing it. 409 for a CMP of another robot model."""
    s = commanded_session(state)
    _, cmp = stored_cmp(state, cache_of(request), body.name)
    if cmp.model_hash != s.robot.model_hash:
        raise ModelMismatchError(f"the CMP {body.name!r} was recorded with another robot model")
    applied = submit(s, SetCmp(body.name, cmp.load_kg, reference_from_cmp(s.robot, cmp)))
    if isinstance(s, SessionProcess):  # and a loop started again (after a crash, a restart) runs it too
        s.carry_cmp(body.name, cmp)
    return CmpResponse(cmp=s.snapshot().cmp, applied=applied, queued=queued(response, applied))
