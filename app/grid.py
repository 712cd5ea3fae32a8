"""``python -m app table --grid``: the paper's force translation against the posture-compensated one.

A grid of pushes (both arms, eight directions, two magnitudes) for the ``vft`` and ``entire`` variants
with each translation; per cell the relative error and the absolute compliance at the maximum
perturbation. Runs on every core (one process each), writes grid.md, grid.csv and grid.png.
"""

from __future__ import annotations

import csv
import itertools
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from app.control import VFT_TRANSLATIONS, ControllerConfig, reference_from_cmp
from app.experiment import Episode, metrics, run_episode
from app.learning import load_or_learn
from app.robot import ARMS
from app.sim import PushProfile

DIRECTIONS: tuple[tuple[float, float, float], ...] = (
    (1.0, 0.0, 0.0),
    (-1.0, 0.0, 0.0),
    (0.0, 1.0, 0.0),
    (0.0, -1.0, 0.0),
    (0.0, 0.0, 1.0),
    (0.0, 0.0, -1.0),
    (1.0, 1.0, 1.0),
    (-1.0, 1.0, -1.0),
)
MAGNITUDES_N = (10.0, 25.0)
GRID_VARIANTS = ("vft", "entire")
PUSH_START_S, PUSH_DURATION_S = 2.0, 3.0
EPISODE_S = PUSH_START_S + PUSH_DURATION_S + 0.5

_WORKER: dict[str, Any] = {}


def _init_worker(load_kg: float, data: str | None) -> None:
    robot, cmp, _ = load_or_learn(load_kg, folder=data)
    _WORKER.update(robot=robot, reference=reference_from_cmp(robot, cmp), free={})


def _free_run(translation: str, variant: str) -> Episode:
    key = (translation, variant)
    if key not in _WORKER["free"]:
        config = ControllerConfig(vft_translation=translation)  # type: ignore[arg-type]
        _WORKER["free"][key] = run_episode(
            _WORKER["robot"], _WORKER["reference"], config, variant, None, duration_s=EPISODE_S
        )
    episode: Episode = _WORKER["free"][key]
    return episode


def _cell(job: tuple[str, str, str, tuple[float, float, float], float]) -> dict[str, Any]:
    translation, variant, arm, direction, peak = job
    push = PushProfile(arm, direction, peak, PUSH_START_S, PUSH_DURATION_S)
    config = ControllerConfig(vft_translation=translation)  # type: ignore[arg-type]
    pushed = run_episode(_WORKER["robot"], _WORKER["reference"], config, variant, push, duration_s=EPISODE_S)
    m = metrics(pushed, _free_run(translation, variant), push)
    return {
        "translation": translation,
        "variant": variant,
        "arm": arm,
        "direction": ",".join(f"{c:g}" for c in direction),
        "peak_n": peak,
        **{
            k: m.get(k)
            for k in (
                "abs_error_m",
                "rel_error_m",
                "compliance_m_per_n",
                "rel_rejection_m_per_n",
                "perturbation_n",
                "other_arm_along_push_m",
                "diverged",
            )
        },
    }


def run_grid(
    out_dir: str | os.PathLike[str], load_kg: float = 2.5, data: str | None = None, workers: int | None = None
) -> list[Path]:
    """Run the grid and write its table and plot; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    load_or_learn(load_kg, folder=data)  # learn once here, not in every worker
    jobs = list(itertools.product(VFT_TRANSLATIONS, GRID_VARIANTS, ARMS, DIRECTIONS, MAGNITUDES_N))
    workers = workers or max(1, min(4, os.cpu_count() or 1))
    with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(load_kg, data)) as pool:
        rows = list(tqdm(pool.map(_cell, jobs), total=len(jobs), desc="grid", unit="push"))
    return write_grid(out, rows)


def summarize(rows: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, float]]:
    """Per (translation, variant): median and worst relative error per newton, median compliance."""
    out = {}
    for translation, variant in itertools.product(VFT_TRANSLATIONS, GRID_VARIANTS):
        cell = [r for r in rows if r["translation"] == translation and r["variant"] == variant]
        ok = [r for r in cell if not r["diverged"]]
        rel = np.array([r["rel_rejection_m_per_n"] for r in ok]) if ok else np.array([np.nan])
        comp = np.array([r["compliance_m_per_n"] for r in ok]) if ok else np.array([np.nan])
        out[(translation, variant)] = {
            "runs": float(len(cell)),
            "diverged": float(len(cell) - len(ok)),
            "rel_mm_per_n_median": float(np.median(rel) * 1e3),
            "rel_mm_per_n_worst": float(np.max(rel) * 1e3),
            "compliance_mm_per_n_median": float(np.median(comp) * 1e3),
        }
    return out


def write_grid(out: Path, rows: list[dict[str, Any]]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    csv_path = out / "grid.csv"
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    summary = summarize(rows)
    lines = [
        "# Force translation: the paper's (force) against posture-compensated (displacement)",
        "",
        f"{len(rows)} pushes: both arms, {len(DIRECTIONS)} directions, {len(MAGNITUDES_N)} magnitudes "
        f"({', '.join(f'{m:g}' for m in MAGNITUDES_N)} N), a {PUSH_DURATION_S:g} s bump each.",
        "",
        "| translation | variant | runs | diverged | relative error, median [mm/N] | worst [mm/N] "
        "| absolute compliance, median [mm/N] |",
        "|---|---|---|---|---|---|---|",
    ]
    for (translation, variant), s in summary.items():
        lines.append(
            f"| {translation} | {variant} | {s['runs']:.0f} | {s['diverged']:.0f} | {s['rel_mm_per_n_median']:.3f} "
            f"| {s['rel_mm_per_n_worst']:.3f} | {s['compliance_mm_per_n_median']:.3f} |"
        )
    md_path = out / "grid.md"
    md_path.write_text("\n".join(lines) + "\n")

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    markers = {"force": "o", "displacement": "^"}
    for ax, variant in zip(axes, GRID_VARIANTS, strict=True):
        for translation in VFT_TRANSLATIONS:
            cell = [
                r for r in rows if r["variant"] == variant and r["translation"] == translation and not r["diverged"]
            ]
            ax.scatter(
                [r["compliance_m_per_n"] * 1e3 for r in cell],
                [r["rel_rejection_m_per_n"] * 1e3 for r in cell],
                marker=markers[translation],
                label=translation,
                alpha=0.7,
            )
        ax.set_title(f"{variant}: each point one push")
        ax.set_xlabel("absolute compliance [mm/N] (more is softer)")
        ax.set_ylabel("relative error [mm/N] (less is better)")
        ax.set_yscale("log")
        ax.legend()
    fig.tight_layout()
    png_path = out / "grid.png"
    fig.savefig(png_path, dpi=120)
    plt.close(fig)
    return [md_path, csv_path, png_path]
