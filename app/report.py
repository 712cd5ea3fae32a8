"""``python -m app table``: Table I next to the paper's numbers, and figures like the paper's 3-8."""

from __future__ import annotations

import csv
import logging
import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from tqdm import tqdm

from app.control import ControllerConfig, reference_from_cmp
from app.control.config import ExpectedTorque
from app.experiment import TAU_TERM_NAMES, Episode, run_experiment
from app.learning import load_or_learn
from app.robot import ARMS
from app.sim import PushProfile, SensorConfig

log = logging.getLogger(__name__)

#: Table I of the paper (errors at the maximum perturbation); None where the paper has "/".
PAPER_TABLE_I: dict[str, dict[str, float | None]] = {
    "rec": {"abs_error_m": None, "rel_error_m": 0.1629, "perturbation_n": 27.6563},
    "biman": {"abs_error_m": 0.0563, "rel_error_m": 0.0246, "perturbation_n": 35.9163},
    "vft": {"abs_error_m": 0.1516, "rel_error_m": 0.1433, "perturbation_n": 21.4106},
    "entire": {"abs_error_m": 0.0688, "rel_error_m": 0.0118, "perturbation_n": 20.4994},
}
VARIANT_ORDER = ("none", "rec", "biman", "vft", "entire")
VARIANT_LABEL = {
    "none": "tau_ff = 0",
    "rec": "tau_ff = tau_rec",
    "biman": "tau_rec + tau_biman",
    "vft": "tau_rec - tau_vft (paper sign)",
    "entire": "entire controller",
}
ROWS = (
    ("abs_error_m", "Absolute error [m]"),
    ("rel_error_m", "Relative error [m]"),
    ("perturbation_n", "Perturbation, estimated, expected torque 'posture' (default) [N]"),
    ("perturbation_recorded_n", "Perturbation, estimated, expected torque 'recorded' (paper: f_dyn + tau_rec) [N]"),
    ("applied_n", "Perturbation, applied [N]"),
    ("hand_distance_error_m", "Hands' distance minus the desired [m]"),
    ("rel_rot_error_rad", "Relative orientation error [rad]"),
    ("abs_rot_error_rad", "Absolute orientation error (turns the relative target) [rad]"),
    ("tracking_abs_max_m", "Tracking, absolute, no push [m]"),
    ("tracking_rel_max_m", "Tracking, relative, no push [m]"),
    ("compliance_m_per_n", "Compliance [m/N]"),
)
#: The rows the paper's Table I has.
PAPER_ROWS = (
    ("abs_error_m", "Absolute error [m]"),
    ("rel_error_m", "Relative error [m]"),
    ("perturbation_n", "Perturbation, estimated from joint torques [N]"),
)
#: The expected-torque mode of the Table's second estimate row (the default's is the first).
OTHER_EXPECTED_TORQUE: ExpectedTorque = "recorded"
#: Fig. 7's second phase (the paper's 23-25 s): the other arm pushed with tau_vft off, at this
#: multiple of the first push ("a twice higher perturbation"), this long after the first push ends [s].
PHASE2_FORCE_FACTOR = 2.0
PHASE2_GAP_S = 2.0


def _fmt(value: Any) -> str:
    if value is None:
        return "/"
    return f"{value:.4f}" if abs(value) >= 1e-3 else f"{value:.2e}"


def table_markdown(
    results: dict[str, dict[str, Any]],
    push: PushProfile,
    load_kg: float,
    notes: list[str] | None = None,
    setup: str = "",
) -> str:
    head = "| | " + " | ".join(VARIANT_LABEL[v] for v in results) + " |"
    lines = [
        f"# Table I, reproduced (push: {push.peak_n:g} N on the {push.arm} TCP along {push.direction}, "
        f"{push.duration_s:g} s bump from t = {push.start_s:g} s; load {load_kg:g} kg per arm{setup})",
        "",
        "Ours (simulation). The estimate is shown under both expected torques: 'posture' (the default)",
        "re-expresses the learned load torque at the actual posture; 'recorded' is the paper's literal",
        "f_dyn + tau_rec (its row comes from a second run in that mode, which also drives tau_vft).",
        "",
        head,
        "|---" * (len(results) + 1) + "|",
    ]
    for key, label in ROWS:
        lines.append(f"| {label} | " + " | ".join(_fmt(results[v].get(key)) for v in results) + " |")
    lines += ["", "The paper (two real LWR-4s, pushed by hand):", "", head, "|---" * (len(results) + 1) + "|"]
    for key, label in PAPER_ROWS:
        cells = [_fmt(PAPER_TABLE_I.get(v, {}).get(key)) if v in PAPER_TABLE_I else "" for v in results]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", *(notes or [])]
    lines.append("")
    return "\n".join(lines)


def _plot_errors(ax_abs: Any, ax_rel: Any, ax_f: Any, ep: Episode, push: PushProfile | None) -> None:
    t = ep.t_s
    if ax_abs is not None:
        ax_abs.plot(t, np.linalg.norm(ep.e_task[:, 0:3], axis=1) * 1000)
        ax_abs.set_ylabel("|e_abs| [mm]")
    ax_rel.plot(t, np.linalg.norm(ep.e_task[:, 6:9], axis=1) * 1000)
    ax_rel.set_ylabel("|e_rel| [mm]")
    if ax_f is not None:
        for i, arm in enumerate(ARMS):
            ax_f.plot(t, np.linalg.norm(ep.wrench_est[:, i, :3], axis=1), label=f"estimated, {arm}")
        if push is not None:
            i = ARMS.index(push.arm)
            ax_f.plot(t, np.linalg.norm(ep.push_n[:, i], axis=1), "k--", lw=1, label=f"applied, {push.arm}")
        ax_f.set_ylabel("force [N]")
        ax_f.legend(fontsize=7, loc="upper right")


def _error_figure(out: Path, name: str, title: str, episode: Episode, push: PushProfile | None, rows: int) -> Path:
    """One figure like the paper's: (|e_abs|,) |e_rel| (and the perturbation) over time."""
    fig, axes = plt.subplots(rows, 1, figsize=(6, 1.9 * rows + 0.4), sharex=True)
    if rows == 3:
        _plot_errors(axes[0], axes[1], axes[2], episode, push)
    elif push is None:
        _plot_errors(axes[0], axes[1], None, episode, None)
    else:
        _plot_errors(None, axes[0], axes[1], episode, push)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    path = out / name
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def phase2_push(push: PushProfile, task_s: float) -> PushProfile | None:
    """Fig. 7's second phase: the other arm, PHASE2_FORCE_FACTOR times the force, after the first push.

    None when it does not fit into the task after the first push.
    """
    start_s = push.start_s + push.duration_s + PHASE2_GAP_S
    if start_s + push.duration_s > task_s:
        return None
    other = ARMS[1 - ARMS.index(push.arm)]
    return replace(push, arm=other, peak_n=PHASE2_FORCE_FACTOR * push.peak_n, start_s=start_s)


def _fig7(out: Path, entire: Episode, push: PushProfile, phase2: tuple[Episode, PushProfile] | None) -> Path:
    """Fig. 7: the entire controller pushed; and, as in the paper's 23-25 s, the other arm pushed without tau_vft.

    The second phase is a second run of the same task (tau_vft off, every other term on); both runs are
    drawn whole on the task's time axis.
    """
    fig, axes = plt.subplots(3, 1, figsize=(6.4, 6.2), sharex=True)
    runs: list[tuple[Episode, PushProfile, str]] = [(entire, push, f"entire, {push.arm} pushed")]
    if phase2 is not None:
        runs.append((phase2[0], phase2[1], f"tau_vft off, {phase2[1].arm} pushed"))
    for ep, p, label in runs:
        i = ARMS.index(p.arm)
        axes[0].plot(ep.t_s, np.linalg.norm(ep.e_task[:, 0:3], axis=1) * 1000, label=label)
        axes[1].plot(ep.t_s, np.linalg.norm(ep.e_task[:, 6:9], axis=1) * 1000, label=label)
        line = axes[2].plot(ep.t_s, np.linalg.norm(ep.wrench_est[:, i, :3], axis=1), label=f"estimated, {label}")
        axes[2].plot(
            ep.t_s,
            np.linalg.norm(ep.push_n[:, i], axis=1),
            "--",
            lw=1,
            color=line[0].get_color(),
            label=f"applied, {p.arm}",
        )
    axes[0].set_ylabel("|e_abs| [mm]")
    axes[1].set_ylabel("|e_rel| [mm]")
    axes[2].set_ylabel("force [N]")
    axes[2].set_xlabel("t [s]")
    axes[0].legend(fontsize=7, loc="upper left")
    axes[2].legend(fontsize=6, loc="upper left")
    title = "Fig. 7: entire controller, perturbed"
    if phase2 is not None:
        title += f"; then {phase2[1].peak_n:g} N on the {phase2[1].arm} arm with tau_vft off (2nd run)"
    axes[0].set_title(title, fontsize=9)
    fig.tight_layout()
    path = out / "fig7_entire_push.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def fig8_joints(episode: Episode, arm: str) -> tuple[int, int]:
    """The paper's joint (the first of the arm) and the arm's joint with the largest mean |tau_rec|."""
    n_arm = episode.tau_terms.shape[2] // 2
    first = ARMS.index(arm) * n_arm
    tau_rec = np.abs(episode.tau_terms[:, TAU_TERM_NAMES.index("tau_rec"), first : first + n_arm]).mean(axis=0)
    return first, first + int(np.argmax(tau_rec))


def vft_cancelled_fraction(episode: Episode, arm: str, k: int) -> float:
    """How much of tau_vft tau_biman cancels on an arm at tick k: -<tau_biman, tau_vft> / |tau_vft|^2 [-]."""
    n_arm = episode.tau_terms.shape[2] // 2
    sl = slice(ARMS.index(arm) * n_arm, (ARMS.index(arm) + 1) * n_arm)
    biman = episode.tau_terms[k, TAU_TERM_NAMES.index("tau_biman"), sl]
    vft = episode.tau_terms[k, TAU_TERM_NAMES.index("tau_vft"), sl]
    return float(-(biman @ vft) / (vft @ vft)) if vft @ vft > 0.0 else 0.0


def _fig8(out: Path, ep: Episode, push: PushProfile, joint_names: tuple[str, ...]) -> Path:
    """Fig. 8 in the paper's sign convention, on the paper's joint and on one where tau_rec is not zero."""
    other = ARMS[1 - ARMS.index(push.arm)]
    joints = fig8_joints(ep, other)
    fig, axes = plt.subplots(len(joints), 1, figsize=(6.4, 2.6 * len(joints) + 0.6), sharex=True)
    # the paper writes tau_ff = tau_rec + tau_biman - tau_vfc; the code adds its tau_vft (its sensor
    # sign), so the paper's tau_vfc is minus the code's tau_vft
    curves = (
        ("tau_rec", 1.0, "tau_rec"),
        ("tau_biman", 1.0, "tau_biman"),
        ("tau_vft", -1.0, "tau_vfc (paper's sign: -tau_vft of the code)"),
        ("tau_ff", 1.0, "tau_ff = tau_rec + tau_biman - tau_vfc"),
    )
    for ax, j in zip(axes, joints, strict=True):
        for name, sign, label in curves:
            ax.plot(
                ep.t_s,
                sign * ep.tau_terms[:, TAU_TERM_NAMES.index(name), j],
                label=label,
                lw=2 if name == "tau_ff" else 1,
            )
        ax.set_ylabel(f"{joint_names[j]} torque [Nm]")
        ax.legend(fontsize=6, loc="best")
    axes[0].set_title(
        f"Fig. 8: feed-forward torque of the {other} arm ({push.arm} pushed, entire), in the paper's sign",
        fontsize=9,
    )
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    path = out / "fig8_feedforward_split.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_figures(
    out: Path,
    episodes: dict[str, Episode],
    free: dict[str, Episode],
    push: PushProfile,
    phase2: tuple[Episode, PushProfile] | None = None,
    joint_names: tuple[str, ...] | None = None,
) -> list[Path]:
    paths = [
        _error_figure(out, "fig3_rec_no_push.png", "Fig. 3: tau_ff = tau_rec, no perturbation", free["rec"], None, 2),
        _error_figure(out, "fig4_rec_push.png", "Fig. 4: tau_ff = tau_rec, perturbed", episodes["rec"], push, 2),
    ]
    for number, variant in ((5, "biman"), (6, "vft")):
        title = f"Fig. {number}: {VARIANT_LABEL[variant]}, perturbed"
        paths.append(_error_figure(out, f"fig{number}_{variant}_push.png", title, episodes[variant], push, 3))
    paths.append(_fig7(out, episodes["entire"], push, phase2))
    n_q = episodes["entire"].tau_terms.shape[2]
    paths.append(_fig8(out, episodes["entire"], push, joint_names or tuple(f"joint {j + 1}" for j in range(n_q))))
    return paths


def write_table(
    out_dir: str | os.PathLike[str],
    push: PushProfile,
    load_kg: float = 2.5,
    data: str | None = None,
    config: ControllerConfig | None = None,
    redundant: bool = False,
    sensor: SensorConfig | None = None,
    rate_hz: float | None = None,
) -> list[Path]:
    """Run all variants with the push, write Table I (Markdown, CSV) and the figures; return the paths.

    sensor, rate_hz: the torque sensors' noise and bias and the control rate (app.experiment.run_episode).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robot, cmp, _ = load_or_learn(load_kg, redundant, folder=data)
    reference = reference_from_cmp(robot, cmp)
    config = config or ControllerConfig()
    other_mode = replace(config, expected_torque=OTHER_EXPECTED_TORQUE)
    results: dict[str, dict[str, Any]] = {}
    pushed: dict[str, Episode] = {}
    free: dict[str, Episode] = {}
    for variant in tqdm(VARIANT_ORDER, desc="variants", unit="variant"):
        runs = run_experiment(robot, cmp, variant, push, config, reference, sensor, rate_hz)
        results[variant], pushed[variant], free[variant] = runs
        recorded, _, _ = run_experiment(robot, cmp, variant, push, other_mode, reference, sensor, rate_hz)
        results[variant]["perturbation_recorded_n"] = recorded["perturbation_n"]
        results[variant]["estimate_error_recorded_n"] = recorded.get("estimate_error_n")
    notes = []
    phase2 = phase2_push(push, cmp.duration_s)
    phase2_run: tuple[Episode, PushProfile] | None = None
    if phase2 is None:
        log.info("Fig. 7's second phase does not fit into the %.1f s task after this push: left out", cmp.duration_s)
    else:
        m2, ep2, _ = run_experiment(robot, cmp, "biman", phase2, config, reference, sensor, rate_hz)
        phase2_run = (ep2, phase2)
        m1 = results["entire"]
        notes.append(
            f"Fig. 7, second phase ({phase2.peak_n:g} N on the {phase2.arm} arm from t = {phase2.start_s:g} s, "
            f"tau_vft off): absolute error {m2['abs_error_m']:.4f} m, {m2['compliance_m_per_n'] * 1e3:.2f} mm/N, "
            f"against {m1['compliance_m_per_n'] * 1e3:.2f} mm/N with tau_vft in the first phase."
        )
    entire = pushed["entire"]
    k = int(np.argmax(np.linalg.norm(entire.push_n[:, ARMS.index(push.arm)], axis=1)))
    other = ARMS[1 - ARMS.index(push.arm)]
    notes.append(
        f"Fig. 8: at the maximum perturbation, tau_biman cancels {vft_cancelled_fraction(entire, other, k):.0%} "
        f"of tau_vft on the {other} arm (-<tau_biman, tau_vft> / |tau_vft|^2 over its joints)."
    )
    md = out / "table1.md"
    setup = ""
    if sensor is not None and not sensor.ideal:
        setup += f"; torque sensors: noise {sensor.noise_std_nm:g} Nm, bias {sensor.bias_nm:g} Nm"
    if rate_hz is not None:
        setup += f"; control at {rate_hz:g} Hz"
    md.write_text(table_markdown(results, push, load_kg, notes, setup))
    csv_path = out / "table1.csv"
    keys = sorted({k for r in results.values() for k in r})
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["source", *keys])
        writer.writeheader()
        for variant in VARIANT_ORDER:
            writer.writerow({"source": "ours", **results[variant]})
        for variant, row in PAPER_TABLE_I.items():
            writer.writerow({"source": "paper", "variant": variant, **row})
    figures = write_figures(out, pushed, free, push, phase2_run, tuple(robot.joint_names))
    return [md, csv_path, *figures]
