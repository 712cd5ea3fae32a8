"""``python -m app table --grid``: every force translation against the variants without one, push by push.

A grid of pushes (both arms, 18 directions, two magnitudes up to the demo's 60 N). On each push run
``rec`` and ``biman`` once (they copy no force) and ``vft`` and ``entire`` with each translation; per
run the Table I errors at the maximum perturbation, the hands' distance and the estimate. The tallies
(``tallies``) compare them push by push, e.g. "rel(entire) < rel(biman) in N of M pushes", and are
written to grid.md with grid.csv (one row per run) and grid.png. Runs on every core (one process each).
"""

from __future__ import annotations

import csv
import itertools
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from app.control import VARIANTS, VFT_TRANSLATIONS, ControllerConfig, reference_from_cmp
from app.experiment import Episode, metrics, run_episode
from app.learning import load_or_learn
from app.robot import ARMS
from app.sim import PushProfile
from app.sweep.spec import load_spec

#: The grid's pushes and variants: the built-in sweep spec app/specs/table_grid.toml (also runnable alone,
#: ``python -m app sweep builtin:table_grid``). The grid itself runs the variants that copy no force once per
#: push rather than once per translation.
GRID_SPEC = load_spec("builtin:table_grid")
DIRECTIONS: tuple[tuple[float, float, float], ...] = tuple(tuple(d) for d in GRID_SPEC.values("push_dir"))
MAGNITUDES_N: tuple[float, ...] = GRID_SPEC.values("push_peak")
(PUSH_START_S,), (PUSH_DURATION_S,) = GRID_SPEC.values("push_start"), GRID_SPEC.values("push_duration")
EPISODE_S = PUSH_START_S + PUSH_DURATION_S + float(GRID_SPEC.tail_s or 0.0)
#: Variants that copy no force (run once per push, whatever the translation), and those that do.
BASELINE_VARIANTS = tuple(v for v in GRID_SPEC.values("variant") if not VARIANTS[v].tau_vft)
TRANSLATED_VARIANTS = tuple(v for v in GRID_SPEC.values("variant") if VARIANTS[v].tau_vft)
GRID_TRANSLATIONS: tuple[str, ...] = GRID_SPEC.values("vft_translation")
#: The translation column of the baseline rows.
NO_TRANSLATION = "-"
#: The metrics kept per run (grid.csv's columns after the push's).
METRIC_KEYS = (
    "abs_error_m",
    "rel_error_m",
    "hand_distance_error_m",
    "rel_rot_error_rad",
    "compliance_m_per_n",
    "rel_rejection_m_per_n",
    "perturbation_n",
    "applied_n",
    "estimate_error_n",
    "other_arm_along_push_m",
    "diverged",
)

Job = tuple[str, str, str, tuple[float, float, float], float]
_WORKER: dict[str, Any] = {}


def grid_jobs(translations: Iterable[str] = GRID_TRANSLATIONS) -> list[Job]:
    """(translation, variant, arm, direction, peak) of every run: the baselines once per push."""
    variants = [(NO_TRANSLATION, v) for v in BASELINE_VARIANTS]
    variants += list(itertools.product(translations, TRANSLATED_VARIANTS))
    return [
        (translation, variant, arm, direction, peak)
        for arm, direction, peak in itertools.product(ARMS, DIRECTIONS, MAGNITUDES_N)
        for translation, variant in variants
    ]


def _config(translation: str) -> ControllerConfig:
    if translation == NO_TRANSLATION:
        return ControllerConfig()
    return ControllerConfig(vft_translation=translation)  # type: ignore[arg-type]


def _init_worker(load_kg: float, data: str | None) -> None:
    robot, cmp, _ = load_or_learn(load_kg, folder=data)
    _WORKER.update(robot=robot, reference=reference_from_cmp(robot, cmp), free={})


def _free_run(translation: str, variant: str) -> Episode:
    key = (translation, variant)
    if key not in _WORKER["free"]:
        _WORKER["free"][key] = run_episode(
            _WORKER["robot"], _WORKER["reference"], _config(translation), variant, None, duration_s=EPISODE_S
        )
    episode: Episode = _WORKER["free"][key]
    return episode


def _cell(job: Job) -> dict[str, Any]:
    translation, variant, arm, direction, peak = job
    push = PushProfile(arm, direction, peak, PUSH_START_S, PUSH_DURATION_S)
    config = _config(translation)
    pushed = run_episode(_WORKER["robot"], _WORKER["reference"], config, variant, push, duration_s=EPISODE_S)
    m = metrics(pushed, _free_run(translation, variant), push)
    return {
        "translation": translation,
        "variant": variant,
        "arm": arm,
        "direction": ",".join(f"{c:g}" for c in direction),
        "peak_n": peak,
        **{k: m.get(k) for k in METRIC_KEYS},
    }


def run_grid(
    out_dir: str | os.PathLike[str], load_kg: float = 2.5, data: str | None = None, workers: int | None = None
) -> list[Path]:
    """Run the grid and write its tallies, table and plot; returns the paths written (grid.md first)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    load_or_learn(load_kg, folder=data)  # learn once here, not in every worker
    jobs = grid_jobs()
    workers = workers or max(1, min(4, os.cpu_count() or 1))
    with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(load_kg, data)) as pool:
        rows = list(tqdm(pool.map(_cell, jobs, chunksize=4), total=len(jobs), desc="grid", unit="run"))
    return write_grid(out, rows)


# -- the tallies ---------------------------------------------------------------------------------

Push = tuple[str, str, float]  # arm, direction, peak [N]


def _by_push(rows: list[dict[str, Any]], translation: str, variant: str) -> dict[Push, dict[str, Any]]:
    return {
        (r["arm"], r["direction"], r["peak_n"]): r
        for r in rows
        if r["translation"] == translation and r["variant"] == variant
    }


def _both_ran(a: dict[Push, dict[str, Any]], b: dict[Push, dict[str, Any]]) -> list[Push]:
    """The pushes of a that b has too, where neither run diverged."""
    return [p for p in a if p in b and not a[p]["diverged"] and not b[p]["diverged"]]


def _count(
    a: dict[Push, dict[str, Any]],
    b: dict[Push, dict[str, Any]],
    holds: Callable[[dict[str, Any], dict[str, Any]], bool],
) -> tuple[int, int, list[Push]]:
    """On the pushes where neither run diverged: how many satisfy holds(a, b), of how many, and where not."""
    pushes = _both_ran(a, b)
    failed = [p for p in pushes if not holds(a[p], b[p])]
    return len(pushes) - len(failed), len(pushes), failed


def _where(pushes: list[Push], limit: int = 6) -> str:
    if not pushes:
        return ""
    shown = ", ".join(f"{arm} ({d}) {peak:g} N" for arm, d, peak in pushes[:limit])
    more = f" and {len(pushes) - limit} more" if len(pushes) > limit else ""
    return f"; not in: {shown}{more}"


def _rel_lower(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return bool(a["rel_error_m"] < b["rel_error_m"])


def _softer(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return bool(a["abs_error_m"] >= 1.5 * b["abs_error_m"])


def _rel_far_below(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return bool(a["rel_error_m"] <= 0.2 * b["rel_error_m"])


def _distance_closer(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return bool(abs(a["hand_distance_error_m"]) < abs(b["hand_distance_error_m"]))


def _estimate_line(label: str, cell: dict[Push, dict[str, Any]]) -> str:
    ok = [(p, r) for p, r in cell.items() if not r["diverged"]]
    if not ok:
        return f"- estimate, {label}: every run diverged"
    errors = np.array([r["estimate_error_n"] / r["applied_n"] for _, r in ok])
    worst = int(np.argmax(errors))
    arm, d, peak = ok[worst][0]
    return (
        f"- estimate error, {label}: median {np.median(errors):.1%}, largest {errors[worst]:.1%} "
        f"({arm} ({d}) {peak:g} N), above 5 % in {int((errors > 0.05).sum())} and above 10 % in "
        f"{int((errors > 0.10).sum())} of {len(ok)} pushes"
    )


def _ratio_lines(entire: dict[Push, dict[str, Any]], biman: dict[Push, dict[str, Any]]) -> list[str]:
    """How far the claims hold, push by push: the error ratios against biman and the hands' relative turn."""
    pushes = _both_ran(entire, biman)
    if not pushes:
        return []
    rel = np.array([entire[p]["rel_error_m"] / biman[p]["rel_error_m"] for p in pushes])
    soft = np.array([entire[p]["abs_error_m"] / biman[p]["abs_error_m"] for p in pushes])
    turn_e = np.array([entire[p]["rel_rot_error_rad"] for p in pushes])
    turn_b = np.array([biman[p]["rel_rot_error_rad"] for p in pushes])
    arm, d, peak = pushes[int(np.argmin(soft))]
    return [
        f"- rel(entire) / rel(biman): median {np.median(rel):.2f}, largest {rel.max():.2f}",
        f"- abs(entire) / abs(biman): median {np.median(soft):.2f}, smallest {soft.min():.3f} ({arm} ({d}) {peak:g} N)",
        f"- relative orientation error(entire) < that of biman in {int((turn_e < turn_b).sum())} of {len(pushes)} "
        f"pushes; medians {np.median(turn_e):.3f} and {np.median(turn_b):.3f} rad",
    ]


def tallies(rows: list[dict[str, Any]]) -> list[str]:
    """The grid's claims push by push, as Markdown lines ("rel(entire) < rel(biman) in N of M pushes")."""
    rec = _by_push(rows, NO_TRANSLATION, "rec")
    biman = _by_push(rows, NO_TRANSLATION, "biman")
    pushes = sorted({(r["arm"], r["direction"], r["peak_n"]) for r in rows})
    translations = [t for t in VFT_TRANSLATIONS if any(r["translation"] == t for r in rows)]
    lines = [f"## Tallies over {len(pushes)} pushes", ""]
    for name, cell in (("rec", rec), ("biman", biman)):
        lines.append(f"- diverged, {name}: {sum(r['diverged'] for r in cell.values())} of {len(cell)}")
    n, m, failed = _count(biman, rec, _rel_far_below)
    lines.append(f"- rel(biman) <= 0.2 rel(rec) in {n} of {m} pushes{_where(failed)}")
    for name, cell in (("rec", rec), ("biman", biman)):
        lines.append(_estimate_line(name, cell))
    for t in translations:
        vft, entire = _by_push(rows, t, "vft"), _by_push(rows, t, "entire")
        lines += ["", f"### translation `{t}`", ""]
        for name, cell in (("vft", vft), ("entire", entire)):
            lines.append(f"- diverged, {name}: {sum(r['diverged'] for r in cell.values())} of {len(cell)}")
        for label, a, b, holds in (
            ("rel(entire) < rel(biman)", entire, biman, _rel_lower),
            ("abs(entire) >= 1.5 abs(biman)", entire, biman, _softer),
            ("abs(vft) >= 1.5 abs(biman)", vft, biman, _softer),
            ("rel(entire) <= 0.2 rel(rec)", entire, rec, _rel_far_below),
            ("|hand distance error(entire)| < |hand distance error(biman)|", entire, biman, _distance_closer),
        ):
            n, m, failed = _count(a, b, holds)
            lines.append(f"- {label} in {n} of {m} pushes{_where(failed)}")
        for peak in MAGNITUDES_N:
            at = {p: r for p, r in entire.items() if p[2] == peak}
            n, m, _ = _count(at, biman, _rel_lower)
            lines.append(f"  - at {peak:g} N: rel(entire) < rel(biman) in {n} of {m}")
        for arm in ARMS:
            at = {p: r for p, r in entire.items() if p[0] == arm}
            n, m, _ = _count(at, biman, _rel_lower)
            lines.append(f"  - pushing the {arm} arm: rel(entire) < rel(biman) in {n} of {m}")
        lines += _ratio_lines(entire, biman)
        lines.append(_estimate_line(f"entire with `{t}`", entire))
        if t != VFT_TRANSLATIONS[0]:
            paper = _by_push(rows, VFT_TRANSLATIONS[0], "entire")
            n, m, _ = _count(entire, paper, _rel_lower)
            lines.append(f"- against `{VFT_TRANSLATIONS[0]}` (entire): lower relative error in {n} of {m} pushes")
            n, m, _ = _count(entire, paper, lambda a, b: bool(a["abs_error_m"] > b["abs_error_m"]))
            lines.append(f"- against `{VFT_TRANSLATIONS[0]}` (entire): more absolute compliance in {n} of {m} pushes")
    return lines


def summarize(rows: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, float]]:
    """Per (translation, variant): runs, diverged, median and worst relative error per newton, median compliance."""
    out = {}
    for translation, variant in dict.fromkeys((r["translation"], r["variant"]) for r in rows):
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


def grid_markdown(rows: list[dict[str, Any]]) -> str:
    pushes = {(r["arm"], r["direction"], r["peak_n"]) for r in rows}
    lines = [
        "# Force translations, push by push",
        "",
        f"{len(pushes)} pushes: both arms, {len(DIRECTIONS)} directions, {len(MAGNITUDES_N)} magnitudes "
        f"({', '.join(f'{m:g}' for m in MAGNITUDES_N)} N), a {PUSH_DURATION_S:g} s sin^2 bump from "
        f"t = {PUSH_START_S:g} s, runs of {EPISODE_S:g} s. Errors at the maximum perturbation; a diverged "
        "run is left out of every comparison it is part of.",
        "",
        "| translation | variant | runs | diverged | relative error, median [mm/N] | worst [mm/N] "
        "| absolute compliance, median [mm/N] |",
        "|---|---|---|---|---|---|---|",
    ]
    for (translation, variant), s in summarize(rows).items():
        lines.append(
            f"| {translation} | {variant} | {s['runs']:.0f} | {s['diverged']:.0f} | {s['rel_mm_per_n_median']:.3f} "
            f"| {s['rel_mm_per_n_worst']:.3f} | {s['compliance_mm_per_n_median']:.3f} |"
        )
    return "\n".join([*lines, "", *tallies(rows), ""])


def write_grid(out: Path, rows: list[dict[str, Any]]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    csv_path = out / "grid.csv"
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    md_path = out / "grid.md"
    md_path.write_text(grid_markdown(rows))

    biman = _by_push(rows, NO_TRANSLATION, "biman")
    translations = [t for t in VFT_TRANSLATIONS if any(r["translation"] == t for r in rows)]
    fig, (ax_scatter, ax_ratio) = plt.subplots(1, 2, figsize=(11, 4.2))
    ok_biman = [r for r in biman.values() if not r["diverged"]]
    ax_scatter.scatter(
        [r["compliance_m_per_n"] * 1e3 for r in ok_biman],
        [r["rel_rejection_m_per_n"] * 1e3 for r in ok_biman],
        marker="x",
        color="0.4",
        label="biman (no translation)",
    )
    for translation in translations:
        entire = _by_push(rows, translation, "entire")
        ok = [r for r in entire.values() if not r["diverged"]]
        ax_scatter.scatter(
            [r["compliance_m_per_n"] * 1e3 for r in ok],
            [r["rel_rejection_m_per_n"] * 1e3 for r in ok],
            alpha=0.7,
            label=f"entire, {translation}",
        )
        ratios = sorted(
            entire[p]["rel_error_m"] / biman[p]["rel_error_m"]
            for p in entire
            if p in biman and not entire[p]["diverged"] and not biman[p]["diverged"]
        )
        ax_ratio.plot(np.arange(1, len(ratios) + 1), ratios, ".-", label=f"entire, {translation}")
    ax_scatter.set_title("each point one push")
    ax_scatter.set_xlabel("absolute compliance [mm/N] (more is softer)")
    ax_scatter.set_ylabel("relative error [mm/N] (less is better)")
    ax_scatter.set_yscale("log")
    ax_scatter.legend(fontsize=8)
    ax_ratio.axhline(1.0, color="k", lw=0.8)
    ax_ratio.set_yscale("log")
    ax_ratio.set_title("rel(entire) / rel(biman), pushes sorted")
    ax_ratio.set_xlabel("pushes, sorted by the ratio [count]")
    ax_ratio.set_ylabel("relative error ratio [-] (below 1: entire wins)")
    ax_ratio.legend(fontsize=8)
    fig.tight_layout()
    png_path = out / "grid.png"
    fig.savefig(png_path, dpi=120)
    plt.close(fig)
    return [md_path, csv_path, png_path]
