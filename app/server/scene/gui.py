"""The scene's shared control panel: switches (with the paper's variant and what each term does),
translation, gains, run buttons, a scripted push and the paper's push, downloads, plots and metrics.

Built once when the session appears. Callbacks send commands; ``sync`` shows the session's values
(changed from the API or another tab) a few times per second, without sending anything back. A value
that is not valid for its control (a non-finite or out-of-range number, an unknown choice) is refused
and the control goes back to its previous value, for everyone.

The panel and the landing page (static/app.js) are two faces of one control path: the run buttons
send what ``/api/control`` sends for the same action (app.server.api.control.CONTROL_COMMANDS), values
are checked by the config dataclasses (Gains, PushProfile), and every command's acknowledgement is
the API's (sent, then applied by the loop or refused with its reason, app.server.api.common), shown
in the panel's "Last command" line. Both use the names in LABELS and list the keys in KEYS. Compare
mode is switched through the API's own function (app.server.api.control.switch_compare), in a thread
of its own (it waits until the new rigs tick).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
from viser import uplot

from app.control import GAIN_LIMITS, TERM_HELP, VARIANTS, VFT_TRANSLATIONS, Gains, Switches, variant_of
from app.errors import BimanualCmpError, InputError
from app.robot import ARMS
from app.server.compare import MAX_RIGS
from app.server.protocol import (
    Command,
    ScriptedPush,
    SetGains,
    SetHistoryJoint,
    SetSwitches,
    SetTranslation,
    Snapshot,
    StartRecording,
    StopRecording,
)
from app.server.publishing import HISTORY_TERMS
from app.server.session import SessionAPI
from app.server.state import ServerState
from app.sim import MAX_PUSH_N, PushProfile

if TYPE_CHECKING:
    from viser._gui_handles import GuiProgressBarHandle  # not exported by viser 1.1.1

log = logging.getLogger(__name__)

PLOT_SECONDS = 10.0
#: A GUI control the user touched is not overwritten from the session for this long [s].
USER_EDIT_HOLD_S = 0.5
EVENTS_SHOWN = 5
SWITCH_NAMES = tuple(Switches._fields)
#: The gains with a slider; range, step and label are app.control.GAIN_LIMITS'.
GAIN_SLIDERS = ("K_q_nm_per_rad", "K_abs_pos_n_per_m", "K_rel_pos_n_per_m", "K_rel_rot_nm_per_rad")
PLOT_COLOURS = ("#d62728", "#1f77b4", "#ff7f0e", "#2ca02c")
#: The paper's perturbation (app.experiment.PushProfile's defaults: 20 N on the left TCP along +y), at once.
PAPER_PUSH = replace(PushProfile(), start_s=0.0)
#: Why "stop trajectory" can leave a small error (app.server.hold).
HOLD_HINT = (
    "Holds the current instant of the task at rest (zero desired velocity). Up to a few mm of error can "
    "remain: the learned tau_rec of that instant also accelerated the load when it was recorded in motion."
)
#: The downloads of a run the panel links to: label -> the API route's last part. They go through the API,
#: so the panel's exports are built, bounded and cached as the page's are (app.server.artefacts).
DOWNLOADS = {"CSV": "csv", "MCAP": "mcap", "Figure": "figure.png"}
#: The names of the run controls, by /api/control action (and the pushes); the page uses the same words.
LABELS = {
    "pause": "Pause",
    "resume": "Resume",
    "step": "Step",
    "reset": "Reset",
    "play": "Play trajectory",
    "stop": "Stop trajectory",
    "push": "Push",
    "paper_push": "Replay the paper's push",
    "compare": "Apply compare",
    "compare_off": "One rig",
}
#: The compare control's hint: what to type (the variants are app.control.VARIANTS).
COMPARE_HINT = (
    "Rigs side by side, one variant each, the main rig first: a comma-separated list of "
    f"{', '.join(VARIANTS)} (e.g. rec,biman,entire; at most {MAX_RIGS}). Blank: one rig. "
    "The loop starts them anew from the start of the task; the CMP, gains and load stay, "
    "a recording in progress is stopped first."
)
#: The keys: (key, what it does). The page handles them, for itself and for the scene it embeds.
KEYS = (
    ("Space", "pause / resume"),
    (".", "step one control tick while paused"),
    ("r", "reset: back to the start, the trajectory plays"),
    ("p", "replay the paper's push"),
    ("1-5", "the variants"),
)
#: How long the panel waits for the loop to apply a command before it says "queued" [s].
ACK_WAIT_S = 3.0


def assign(handle: Any, value: Any) -> None:
    """Set a GUI input's value (mypy reads viser's generic ``value`` property as read-only)."""
    handle.value = value


def keys_text() -> str:
    """The keys as the panel lists them."""
    variants = ", ".join(f"{i + 1} {name}" for i, name in enumerate(VARIANTS))
    rows = [f"| `{key}` | {what}{': ' + variants if key == '1-5' else ''} |" for key, what in KEYS]
    return "\n".join(
        ["Keys work on the landing page and in the scene embedded there.", "", "| key | |", "|---|---|", *rows]
    )


def control_command(action: str) -> Command | None:
    """What /api/control sends for an action (None if this server's loop has no such action)."""
    from app.server.api.control import CONTROL_COMMANDS  # the API's table: one mapping for both UIs

    return CONTROL_COMMANDS.get(action)


def acknowledge(session: SessionAPI, seq: int, timeout_s: float = ACK_WAIT_S) -> str:
    """The API's acknowledgement of a sent command: "done", "queued: ..." or "refused: <reason>"."""
    from fastapi import HTTPException

    from app.server.api.common import refuse_if_refused, wait_for

    applied = wait_for(session, lambda snap: snap.commands_applied >= seq and snap.tick > 0, timeout_s)
    try:
        refuse_if_refused(session.result(seq))
    except HTTPException as exc:
        return f"refused: {exc.detail}"
    return "done" if applied else "queued: the loop applies it when it catches up"


class SceneGui:
    """The shared control panel (see the module docstring)."""

    gui_status: viser.GuiMarkdownHandle
    gui_progress: GuiProgressBarHandle
    gui_pause: viser.GuiButtonHandle
    gui_reset: viser.GuiButtonHandle
    gui_trajectory: viser.GuiButtonHandle
    gui_recording: viser.GuiButtonHandle
    gui_show_frames: viser.GuiCheckboxHandle
    gui_joint: viser.GuiDropdownHandle[str]
    gui_translation: viser.GuiDropdownHandle[str]
    gui_plot_errors: viser.GuiUplotHandle
    gui_plot_forces: viser.GuiUplotHandle
    gui_plot_terms: viser.GuiUplotHandle
    gui_metrics: viser.GuiMarkdownHandle
    gui_variant: viser.GuiMarkdownHandle
    gui_push_arm: viser.GuiDropdownHandle[str]
    gui_push_direction: viser.GuiVector3Handle
    gui_push_peak: viser.GuiNumberHandle[float]
    gui_push_duration: viser.GuiNumberHandle[float]
    gui_push: viser.GuiButtonHandle
    gui_paper_push: viser.GuiButtonHandle
    gui_push_status: viser.GuiMarkdownHandle
    gui_ack: viser.GuiMarkdownHandle
    gui_step: viser.GuiButtonHandle
    gui_variants: viser.GuiButtonGroupHandle
    gui_downloads: viser.GuiMarkdownHandle
    gui_compare: viser.GuiTextHandle
    gui_compare_apply: viser.GuiButtonHandle
    gui_compare_off: viser.GuiButtonHandle

    def __init__(self, state: ServerState, on_show_frames: Callable[[bool], None]) -> None:
        self._state = state
        self._on_show_frames = on_show_frames
        self._lock = threading.RLock()
        self._sync_local = threading.local()  # marks GUI assignments made by the sync itself
        self._pending_switches: tuple[Switches, float] | None = None
        self._pending_gains: tuple[Gains, float] | None = None
        self.gui_switches: dict[str, viser.GuiCheckboxHandle] = {}
        self.gui_gains: dict[str, viser.GuiSliderHandle[float]] = {}
        self._good: dict[str, Any] = {}  # the last accepted value of each control
        self._acks: dict[str, int] = {}  # label -> the newest command sent under it, waiting for its ack
        self._ack_wake = threading.Condition(self._lock)
        self._ack_thread: threading.Thread | None = None
        self._shown_rigs: str | None = None  # the compare list the panel last showed (compare_text)

    # -- building ----------------------------------------------------------------------------------
    def build_status(self, gui: viser.GuiApi) -> None:
        gui.configure_theme(control_width="medium", show_share_button=False)
        self.gui_status = gui.add_markdown(self.status_text(), order=0)
        self.gui_progress = gui.add_progress_bar(100 * self._state.learning_progress, animated=True, order=1)

    def build(self, gui: viser.GuiApi, session: SessionAPI) -> None:
        snap = session.snapshot()
        self.gui_ack = gui.add_markdown("", order=2)
        with gui.add_folder("Feed-forward terms", order=10):
            self.gui_variant = gui.add_markdown(variant_text(snap.switches))
            self.gui_variants = gui.add_button_group("Variant", tuple(VARIANTS), hint="keys 1-5 on the page")

            @self.gui_variants.on_click
            def _(event: viser.GuiEvent[viser.GuiButtonGroupHandle]) -> None:
                self.on_variant_clicked(str(event.target.value))

            for name in SWITCH_NAMES:
                box = gui.add_checkbox(name, bool(getattr(snap.switches, name)), hint=TERM_HELP[name])
                box.on_update(self._switch_callback(name))
                self.gui_switches[name] = box
            self.gui_translation = gui.add_dropdown(
                "tau_vft copies", VFT_TRANSLATIONS, initial_value=snap.vft_translation
            )
            self._good["translation"] = snap.vft_translation

            @self.gui_translation.on_update
            def _(event: viser.GuiEvent[viser.GuiDropdownHandle[str]]) -> None:
                self.on_translation_changed(event.target.value)

        with gui.add_folder("Compare mode", order=15):
            gui.add_markdown(f"One rig per variant, the main rig first: {', '.join(VARIANTS)}.")
            self._shown_rigs = compare_text(snap)
            self.gui_compare = gui.add_text("Rigs", self._shown_rigs, hint=COMPARE_HINT)
            self.gui_compare_apply = gui.add_button(LABELS["compare"], hint=COMPARE_HINT)
            self.gui_compare_apply.on_click(self._on_compare_event)
            self.gui_compare_off = gui.add_button(LABELS["compare_off"], hint="out of compare mode: the main rig only")
            self.gui_compare_off.on_click(self._on_compare_off_event)
        with gui.add_folder("Gains", order=20):
            for field in GAIN_SLIDERS:
                limit = GAIN_LIMITS[field]
                value = float(np.clip(getattr(snap.gains, field), limit.low, limit.high))
                slider = gui.add_slider(
                    limit.label, min=limit.low, max=limit.high, step=limit.step, initial_value=value
                )
                slider.on_update(self._gain_callback(field))
                self.gui_gains[field] = slider
        with gui.add_folder("Run", order=30):
            self.gui_pause = gui.add_button(LABELS["pause"], icon=viser.Icon.PLAYER_PAUSE, hint="key: space")
            self.gui_pause.on_click(lambda _: self.on_pause_clicked())
            self.gui_step = gui.add_button(LABELS["step"], hint="one control tick while paused (key: .)")
            self.gui_step.on_click(lambda _: self.on_step_clicked())
            self.gui_reset = gui.add_button(
                LABELS["reset"], icon=viser.Icon.REFRESH, hint="back to the start, the trajectory plays (key: r)"
            )
            self.gui_reset.on_click(lambda _: self.on_reset_clicked())
            self.gui_trajectory = gui.add_button(LABELS["stop"], hint=HOLD_HINT)
            self.gui_trajectory.on_click(lambda _: self.on_trajectory_clicked())
            self.gui_recording = gui.add_button("Start recording", icon=viser.Icon.PLAYER_RECORD)
            self.gui_recording.on_click(lambda _: self.on_recording_clicked())
        with gui.add_folder("Scripted push", order=35):
            p = PAPER_PUSH
            self.gui_push_arm = gui.add_dropdown("Arm", ARMS, initial_value=p.arm)
            self.gui_push_direction = gui.add_vector3("Direction", p.direction, step=0.1, hint="world, normalised")
            self.gui_push_peak = gui.add_number("Peak [N]", p.peak_n, min=0.0, max=MAX_PUSH_N, step=1.0)
            self.gui_push_duration = gui.add_number("Duration [s]", p.duration_s, min=0.01, max=600.0, step=0.5)
            self.gui_push = gui.add_button(LABELS["push"], icon=viser.Icon.HAND_FINGER)
            self.gui_push.on_click(self._on_push_event)
            d = ", ".join(f"{v:g}" for v in p.direction)
            self.gui_paper_push = gui.add_button(
                LABELS["paper_push"],
                hint=f"{p.peak_n:g} N on the {p.arm} TCP along ({d}), a sin² bump over {p.duration_s:g} s (key: p)",
            )
            self.gui_paper_push.on_click(self._on_paper_push_event)
            self.gui_push_status = gui.add_markdown("")
        with gui.add_folder("Downloads", order=38):
            self.gui_downloads = gui.add_markdown("no run recorded yet")
        with gui.add_folder("Interaction", order=40):
            self.gui_show_frames = gui.add_checkbox(
                "Show absolute frames", False, hint="yellow: actual, white: desired"
            )
            self.gui_show_frames.on_update(lambda ev: self._on_show_frames(bool(ev.target.value)))
        with gui.add_folder("Plots", order=50):
            names = list(session.robot.joint_names)
            self.gui_joint = gui.add_dropdown("Joint", names, initial_value=names[snap.history_joint])
            self._good["joint"] = names[snap.history_joint]

            @self.gui_joint.on_update
            def _(event: viser.GuiEvent[viser.GuiDropdownHandle[str]]) -> None:
                self.on_joint_changed(event.target.value)

            self.gui_plot_errors = self._add_plot(gui, "Task errors [mm]", ("|e_abs|", "|e_rel|"))
            self.gui_plot_forces = self._add_plot(
                gui, "Forces [N]", ("applied left", "applied right", "estimated left", "estimated right")
            )
            self.gui_plot_terms = self._add_plot(gui, "Torque terms [Nm]", HISTORY_TERMS)
        with gui.add_folder("Metrics", order=60):
            self.gui_metrics = gui.add_markdown("")
        with gui.add_folder("Keys", order=70, expand_by_default=False):
            gui.add_markdown(keys_text())
        self.gui_progress.visible = False

    @staticmethod
    def _add_plot(gui: viser.GuiApi, title: str, labels: tuple[str, ...]) -> viser.GuiUplotHandle:
        series: list[uplot.Series] = [{"label": "t [s]"}]
        series += [
            {"label": lab, "stroke": PLOT_COLOURS[i % len(PLOT_COLOURS)], "width": 1.5} for i, lab in enumerate(labels)
        ]
        data = tuple(np.zeros(2) if i else np.array([0.0, 0.02]) for i in range(len(labels) + 1))
        return gui.add_uplot(
            data,
            tuple(series),
            title=title,
            height=170,
            scales={"x": {"time": False}},
            legend={"show": True, "live": False},
        )

    def clear(self) -> None:
        self.gui_switches.clear()
        self.gui_gains.clear()
        self._good.clear()
        with self._lock:
            self._acks.clear()
            self.__dict__.pop("gui_ack", None)  # the panel is gone: a late acknowledgement has nowhere to go

    # -- callbacks ---------------------------------------------------------------------------------
    def _switch_callback(self, name: str) -> Any:
        def on_update(event: viser.GuiEvent[viser.GuiCheckboxHandle]) -> None:
            self.on_switch_changed(name, event.target.value)

        return on_update

    def _gain_callback(self, field: str) -> Any:
        def on_update(event: viser.GuiEvent[viser.GuiSliderHandle[float]]) -> None:
            self.on_gain_changed(field, event.target.value)

        return on_update

    def on_switch_changed(self, name: str, value: Any) -> Switches | None:
        """A switch checkbox changed: send the switches with this one changed.

        Returns:
            The switches sent, or None (no session, a sync-made change, or a refused value).
        """
        session = self._state.session
        if session is None or self._in_sync() or name not in SWITCH_NAMES:
            return None
        if not isinstance(value, bool):
            self._restore(self.gui_switches.get(name), bool(getattr(session.snapshot().switches, name)))
            return None
        with self._lock:
            base = self._recent(self._pending_switches) or session.snapshot().switches
            new = base._replace(**{name: value})
            self._pending_switches = (new, time.monotonic())
            self._send(session, name, SetSwitches(new))
        return new

    def on_translation_changed(self, translation: Any) -> str | None:
        """The translation dropdown changed: what tau_vft copies, the force (paper) or the displacement."""
        session = self._state.session
        if session is None or self._in_sync():
            return None
        if translation not in VFT_TRANSLATIONS:
            self._restore(getattr(self, "gui_translation", None), self._good.get("translation"))
            return None
        self._good["translation"] = translation
        self._send(session, "tau_vft copies", SetTranslation(translation))
        return str(translation)

    def on_gain_changed(self, field: str, value: Any) -> Gains | None:
        """A gain slider moved: send the gains with this field changed (the others as they are).

        Returns:
            The gains sent, or None (no session, a sync-made change, or a refused value: then the
            slider goes back to the gain in force).
        """
        session = self._state.session
        if session is None or self._in_sync() or field not in GAIN_SLIDERS:
            return None
        with self._lock:
            base = self._recent(self._pending_gains) or session.snapshot().gains
            try:
                new = base.updated(**{field: value})  # Gains checks the value: the one place for it
            except InputError as exc:
                log.warning("gain refused: %s", exc)
                self._show_ack(field, f"refused: {exc}")
                self._restore(self.gui_gains.get(field), float(getattr(base, field)))
                return None
            self._pending_gains = (new, time.monotonic())
            self._send(session, field, SetGains(new))
        return new

    def on_joint_changed(self, joint_name: Any) -> int | None:
        """The plotted joint changed: the session records that joint's torque terms from now on."""
        session = self._state.session
        if session is None or self._in_sync():
            return None
        if joint_name not in session.robot.joint_names:
            self._restore(getattr(self, "gui_joint", None), self._good.get("joint"))
            return None
        self._good["joint"] = joint_name
        joint = session.robot.joint_names.index(joint_name)
        self._send(session, "plotted joint", SetHistoryJoint(joint))
        return joint

    def _on_push_event(self, _: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        self.on_push_clicked()

    def _on_paper_push_event(self, _: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        self.send_push(PAPER_PUSH)

    def on_push_clicked(self) -> PushProfile | None:
        """The push button: the push set in the panel (refused values are reported there)."""
        try:
            push = PushProfile(
                str(self.gui_push_arm.value),
                tuple(float(v) for v in self.gui_push_direction.value),  # type: ignore[arg-type]
                float(self.gui_push_peak.value),
                0.0,
                float(self.gui_push_duration.value),
            )
        except (BimanualCmpError, TypeError, ValueError) as exc:  # UnknownNameError too: an arm that is none
            why = " (the peak is the force's magnitude: reverse the direction to push the other way)"
            negative = isinstance(self.gui_push_peak.value, int | float) and self.gui_push_peak.value < 0
            self.gui_push_status.content = f"push refused: {exc}{why if negative else ''}"
            self._show_ack(LABELS["push"], f"refused: {exc}")
            return None
        return self.send_push(push)

    def send_push(self, push: PushProfile) -> PushProfile | None:
        """Send a scripted push starting now; returns it (None without a session)."""
        session = self._state.session
        if session is None:
            return None
        self._send(session, LABELS["push"], ScriptedPush(push))
        self.gui_push_status.content = f"pushing the {push.arm} arm: {push.peak_n:g} N peak over {push.duration_s:g} s"
        return push

    def last_run_id(self) -> str | None:
        """The newest run log's id (None while there is none)."""
        metas, _ = self._state.runs.listing()
        return str(metas[0]["run_id"]) if metas else None

    def on_control(self, action: str) -> int | None:
        """A run control: send what /api/control sends for the action (returns the command's number)."""
        session = self._state.session
        if session is None:
            return None
        command = control_command(action)
        if command is None:
            self._show_ack(LABELS.get(action, action), "refused: this server's loop has no such action yet")
            return None
        return self._send(session, LABELS.get(action, action), command)

    def on_pause_clicked(self) -> None:
        session = self._state.session
        if session is not None:
            self.on_control("resume" if session.snapshot().paused else "pause")

    def on_step_clicked(self) -> None:
        session = self._state.session
        if session is not None and not session.snapshot().paused:
            self._show_ack(LABELS["step"], "refused: pause first, then Step advances one control tick")
            return
        self.on_control("step")

    def on_reset_clicked(self) -> None:
        self.on_control("reset")

    def on_trajectory_clicked(self) -> None:
        session = self._state.session
        if session is not None:
            self.on_control("stop" if session.snapshot().playing else "play")

    def on_variant_clicked(self, variant: str) -> Switches | None:
        """A variant button: the switches of that variant of the paper (as POST /api/switches {variant})."""
        session = self._state.session
        if session is None or variant not in VARIANTS:
            return None
        self._send(session, f"variant {variant}", SetSwitches(VARIANTS[variant]))
        return VARIANTS[variant]

    def _on_compare_event(self, _: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        self.on_compare_clicked()

    def _on_compare_off_event(self, _: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        self.on_compare_clicked("")

    def on_compare_clicked(self, text: str | None = None) -> threading.Thread | None:
        """Apply compare (the list in the panel, or text): the API's switch, in a thread of its own; its
        answer ("done: ..." or "refused: <the API's reason>") shows in the "Last command" line."""
        if self._state.session is None:
            return None
        chosen = str(self.gui_compare.value) if text is None else text
        label = LABELS["compare" if chosen.strip() else "compare_off"]
        self._show_ack(label, "switching: the loop starts the new rigs")
        worker = threading.Thread(target=self._switch_compare, args=(label, chosen), name="scene-compare", daemon=True)
        worker.start()
        return worker

    def _switch_compare(self, label: str, text: str) -> None:
        from fastapi import HTTPException

        from app.server.api.control import switch_compare  # the API's own path: one for both UIs

        try:
            done = switch_compare(self._state, text)
        except HTTPException as exc:
            self._show_ack(label, f"refused: {exc.detail}")
            return
        self._show_ack(label, f"done: {done.describe()}")

    def on_recording_clicked(self) -> None:
        session = self._state.session
        if session is not None:
            recording = session.snapshot().recording
            command = StopRecording(recording) if recording else StartRecording(note="viser scene")
            self._send(session, "Stop recording" if recording else "Start recording", command)

    # -- acknowledgements --------------------------------------------------------------------------
    def _send(self, session: SessionAPI, label: str, command: Command) -> int | None:
        """Queue a command now, and show its acknowledgement when the loop has applied (or refused) it."""
        try:
            seq = session.submit(command)
        except InputError as exc:  # the queue is full: say so, as the API's 429 does
            self._show_ack(label, f"refused: {exc}")
            return None
        with self._lock:
            self._acks[label] = seq
            if self._ack_thread is None or not self._ack_thread.is_alive():
                self._ack_thread = threading.Thread(target=self._ack_loop, name="scene-acks", daemon=True)
                self._ack_thread.start()
            self._ack_wake.notify()
        return seq

    def _ack_loop(self) -> None:
        while True:
            with self._lock:
                if not self._acks and not self._ack_wake.wait(timeout=5.0) and not self._acks:
                    self._ack_thread = None
                    return
                if not self._acks:
                    continue
                label, seq = next(iter(self._acks.items()))
            session = self._state.session
            text = acknowledge(session, seq) if session is not None else "refused: no live session"
            with self._lock:
                if self._acks.get(label) == seq:
                    del self._acks[label]
            self._show_ack(label, text)

    def _show_ack(self, label: str, text: str) -> None:
        handle = getattr(self, "gui_ack", None)
        if handle is not None:
            handle.content = f"**Last command** {label}: {text}"

    def _restore(self, handle: Any, value: Any) -> None:
        """Put a control back to value without sending anything (a refused edit)."""
        if handle is not None and value is not None:
            with self._syncing():
                assign(handle, value)

    def _in_sync(self) -> bool:
        return bool(getattr(self._sync_local, "active", False))

    @contextlib.contextmanager
    def _syncing(self) -> Iterator[None]:
        """GUI assignments made inside fire our callbacks synchronously; they must not send commands."""
        self._sync_local.active = True
        try:
            yield
        finally:
            self._sync_local.active = False

    @staticmethod
    def _recent(pending: tuple[Any, float] | None) -> Any:
        """The value this scene sent last, while the session may not have published it yet."""
        if pending is not None and time.monotonic() - pending[1] < USER_EDIT_HOLD_S:
            return pending[0]
        return None

    # -- sync --------------------------------------------------------------------------------------
    def status_text(self) -> str:
        st = self._state
        if st.status == "error":
            return f"**Error:** {st.error or 'unknown'}"
        if st.session is None:
            if st.learning_progress < 1.0 or not st.doing:
                progress = 100 * st.learning_progress
                return f"**{st.status}**: learning the CMP, {progress:.0f} %. The scene appears when it is ready."
            # the CMP is there: what the server does until the loop runs (compiling the law, starting the loop)
            return f"**{st.status}**: {st.doing}. The scene appears when it is ready."
        health = st.session.health()
        if not health.ready:
            return f"**{health.state}**: {health.reason}"
        return f"**{st.status}** (clients: {st.scene_clients})"

    def update_status(self) -> None:
        self.gui_status.content = self.status_text()
        assign(self.gui_progress, float(np.clip(100 * self._state.learning_progress, 0.0, 100.0)))

    def sync(self, session: SessionAPI, snap: Snapshot) -> None:
        """Show the session's switches/gains/state in the GUI (changes from the API or other tabs)."""
        now = time.time()

        def free(handle: viser.GuiInputHandle[Any]) -> bool:
            return now - handle.update_timestamp >= USER_EDIT_HOLD_S

        with self._syncing():
            for name, box in self.gui_switches.items():
                on = bool(getattr(snap.switches, name))
                if box.value != on and free(box):
                    assign(box, on)
            for field, slider in self.gui_gains.items():
                gain = float(np.clip(getattr(snap.gains, field), slider.min, slider.max))
                if not (abs(float(slider.value) - gain) <= 1e-9) and free(slider):  # NaN-safe
                    assign(slider, gain)
            joint = session.robot.joint_names[snap.history_joint]
            if self.gui_joint.value != joint and free(self.gui_joint):
                assign(self.gui_joint, joint)
                self._good["joint"] = joint
            if self.gui_translation.value != snap.vft_translation and free(self.gui_translation):
                assign(self.gui_translation, snap.vft_translation)
                self._good["translation"] = snap.vft_translation
        self.gui_pause.label = LABELS["resume"] if snap.paused else LABELS["pause"]
        self.gui_pause.icon = viser.Icon.PLAYER_PLAY if snap.paused else viser.Icon.PLAYER_PAUSE
        self.gui_trajectory.label = LABELS["play"] if not snap.playing else LABELS["stop"]
        self.gui_recording.label = "Stop recording" if snap.recording else "Start recording"
        rigs = compare_text(snap)
        if rigs != self._shown_rigs:  # only when the rigs change: never over what someone is typing
            self._shown_rigs = rigs
            with self._syncing():
                assign(self.gui_compare, rigs)
        self.gui_status.content = self.status_text()
        self.gui_metrics.content = metrics_text(session)
        self.gui_variant.content = variant_text(snap.switches)
        run_id = snap.recording or self.last_run_id()
        self.gui_downloads.content = downloads_text(snap.recording, run_id)

    def update_plots(self, session: SessionAPI) -> None:
        h = session.history()
        if len(h.get("t_s", ())) < 2:
            return
        n = int(PLOT_SECONDS * 50)
        t = np.asarray(h["t_s"][-n:], dtype=float)
        e_abs = 1e3 * np.asarray(h["e_abs_m"][-n:], dtype=float)
        e_rel = 1e3 * np.asarray(h["e_rel_m"][-n:], dtype=float)
        applied = np.asarray(h["applied_n"][-n:], dtype=float).reshape(-1, 2)
        estimated = np.asarray(h["estimated_n"][-n:], dtype=float).reshape(-1, 2)
        terms = np.asarray(h["terms_joint"][-n:], dtype=float).reshape(-1, len(HISTORY_TERMS))
        m = min(len(t), len(e_abs), len(e_rel), len(applied), len(estimated), len(terms))
        t = t[-m:]
        self.gui_plot_errors.data = (t, e_abs[-m:], e_rel[-m:])
        self.gui_plot_forces.data = (t, applied[-m:, 0], applied[-m:, 1], estimated[-m:, 0], estimated[-m:, 1])
        self.gui_plot_terms.data = (t, *(terms[-m:, k] for k in range(len(HISTORY_TERMS))))


def compare_text(snap: Snapshot) -> str:
    """The compare list of a snapshot's rigs, as the compare control takes it ("" for one rig): each
    rig's variant (the main rig's name, its list entry, when its switches form none)."""
    return ",".join(r.variant or r.name for r in snap.rigs)


def variant_text(switches: Switches) -> str:
    """The variant line and one line per term for the panel."""
    variant = variant_of(switches)
    head = f"**Variant: {variant}**" if variant else "**Custom switches** (none of the paper's variants)"
    lines = [f"- `{n}` {'on' if getattr(switches, n) else 'off'}: {TERM_HELP[n]}" for n in SWITCH_NAMES]
    return "\n".join([head, "", *lines])


def downloads_text(recording: str | None, run_id: str | None) -> str:
    """The panel's line about the last run, with links to its downloads once it has stopped."""
    if run_id is None:
        return "no run recorded yet"
    if recording:
        return f"recording: `{run_id}` (its downloads follow when it stops)"
    links = " · ".join(f"[{label}](/api/runs/{run_id}/{route})" for label, route in DOWNLOADS.items())
    return f"last run: `{run_id}`: {links}"


def metrics_text(session: SessionAPI) -> str:
    """The metrics panel's Markdown."""
    m = session.metrics()
    loop = m["loop"]
    lines = [
        "| | |",
        "|---|---|",
        f"| e_abs / e_rel | {1e3 * m['e_abs_m']:.1f} / {1e3 * m['e_rel_m']:.1f} mm |",
        f"| e_rel rotation | {np.rad2deg(m['e_rel_rot_rad']):.2f} deg |",
        f"| applied L / R | {m['applied_n'][0]:.1f} / {m['applied_n'][1]:.1f} N |",
        f"| estimated L / R | {m['estimated_n'][0]:.1f} / {m['estimated_n'][1]:.1f} N |",
        f"| loop | {loop['rate_hz']:.0f} Hz, lag p50 {loop['lag_p50_ms']:.2f} / p99 {loop['lag_p99_ms']:.2f} ms |",
        f"| overruns | {loop['overruns']:.0f} |",
        f"| state | {'paused' if m['paused'] else 'running'}, trajectory {'on' if m['playing'] else 'held'} |",
        f"| safety stop | {'**ACTIVE**' if m['safety_stop'] else 'no'} |",
        f"| recording | {m['recording'] or '-'} |",
    ]
    if not m["playing"]:
        lines.append(f"\n*Trajectory held at task time {m['traj_t_s']:.2f} s.* {HOLD_HINT}\n")
    events = session.recent_events(EVENTS_SHOWN)
    if events:
        lines.append("\n**Last events**\n")
        lines += [f"- t={e.sim_t_s:.1f} s, {e.kind}: {e.message}" for e in reversed(events)]
    return "\n".join(lines)
