"""``python -m app table``: Table I next to the paper's numbers, and figures like the paper's 3-8."""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from tqdm import tqdm

from app.control import ControllerConfig, reference_from_cmp
from app.experiment import Episode, run_experiment
from app.learning import load_or_learn
from app.robot import ARMS
from app.sim import PushProfile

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
    ("perturbation_n", "Perturbation, estimated [N]"),
    ("applied_n", "Perturbation, applied [N]"),
    ("tracking_abs_max_m", "Tracking, absolute, no push [m]"),
    ("tracking_rel_max_m", "Tracking, relative, no push [m]"),
    ("compliance_m_per_n", "Compliance [m/N]"),
)


def _fmt(value: Any) -> str:
    if value is None:
        return "/"
    return f"{value:.4f}" if abs(value) >= 1e-3 else f"{value:.2e}"


def table_markdown(results: dict[str, dict[str, Any]], push: PushProfile, load_kg: float) -> str:
    head = "| | " + " | ".join(VARIANT_LABEL[v] for v in results) + " |"
    lines = [
        f"# Table I, reproduced (push: {push.peak_n:g} N on the {push.arm} TCP along {push.direction}, "
        f"{push.duration_s:g} s bump from t = {push.start_s:g} s; load {load_kg:g} kg per arm)",
        "",
        "Ours (simulation):",
        "",
        head,
        "|---" * (len(results) + 1) + "|",
    ]
    for key, label in ROWS:
        lines.append(f"| {label} | " + " | ".join(_fmt(results[v].get(key)) for v in results) + " |")
    lines += ["", "The paper (two real LWR-4s, pushed by hand):", "", head, "|---" * (len(results) + 1) + "|"]
    for key, label in ROWS[:3]:
        cells = [_fmt(PAPER_TABLE_I.get(v, {}).get(key)) if v in PAPER_TABLE_I else "" for v in results]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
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


def write_figures(out: Path, episodes: dict[str, Episode], free: dict[str, Episode], push: PushProfile) -> list[Path]:
    paths = [
        _error_figure(out, "fig3_rec_no_push.png", "Fig. 3: tau_ff = tau_rec, no perturbation", free["rec"], None, 2),
        _error_figure(out, "fig4_rec_push.png", "Fig. 4: tau_ff = tau_rec, perturbed", episodes["rec"], push, 2),
    ]
    for number, variant in ((5, "biman"), (6, "vft"), (7, "entire")):
        title = f"Fig. {number}: {VARIANT_LABEL[variant]}, perturbed"
        paths.append(_error_figure(out, f"fig{number}_{variant}_push.png", title, episodes[variant], push, 3))

    # Fig. 8: the feed-forward torque of the first joint of the arm that was *not* pushed
    other = 1 - ARMS.index(push.arm)
    n_arm = episodes["entire"].tau_terms.shape[2] // 2
    j = other * n_arm
    ep = episodes["entire"]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for idx, name in enumerate(("tau_rec", "tau_biman", "tau_vft", "tau_ff")):
        ax.plot(ep.t_s, ep.tau_terms[:, idx, j], label=name, lw=2 if name == "tau_ff" else 1)
    ax.set_title(f"Fig. 8: feed-forward torque, {ARMS[other]} arm joint 1 (entire)", fontsize=10)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("torque [Nm]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    paths.append(out / "fig8_feedforward_split.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def write_table(
    out_dir: str | os.PathLike[str],
    push: PushProfile,
    load_kg: float = 2.5,
    data: str | None = None,
    config: ControllerConfig | None = None,
    redundant: bool = False,
) -> list[Path]:
    """Run all variants with the push, write Table I (Markdown, CSV) and the figures; return the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robot, cmp, _ = load_or_learn(load_kg, redundant, folder=data)
    reference = reference_from_cmp(robot, cmp)
    config = config or ControllerConfig()
    results: dict[str, dict[str, Any]] = {}
    pushed: dict[str, Episode] = {}
    free: dict[str, Episode] = {}
    for variant in tqdm(VARIANT_ORDER, desc="variants", unit="variant"):
        results[variant], pushed[variant], free[variant] = run_experiment(robot, cmp, variant, push, config, reference)
    md = out / "table1.md"
    md.write_text(table_markdown(results, push, load_kg))
    csv_path = out / "table1.csv"
    keys = sorted({k for r in results.values() for k in r})
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["source", *keys])
        writer.writeheader()
        for variant in VARIANT_ORDER:
            writer.writerow({"source": "ours", **results[variant]})
        for variant, row in PAPER_TABLE_I.items():
            writer.writerow({"source": "paper", "variant": variant, **row})
    return [md, csv_path, *write_figures(out, pushed, free, push)]
