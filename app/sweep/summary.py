"""A sweep's summary: per variant and force translation, the Pareto front of absolute compliance
against relative error, and the cases that diverged or failed (summary.md and summary.png).

Both axes are per newton of the applied push, so pushes of different magnitudes compare:
``compliance_m_per_n`` (absolute displacement per newton: more is softer, the CMP's point) and
``rel_rejection_m_per_n`` (relative error per newton: less keeps the carried object). A case is on
the front when no other case of its variant and translation is at least as soft and at least as good
at the relative task, and better at one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from app.sweep.spec import PARAMETERS, Spec

Row = dict[str, Any]
X_KEY, Y_KEY = "compliance_m_per_n", "rel_rejection_m_per_n"
GROUP_KEYS = ("variant", "vft_translation")
#: Rows listed per table in summary.md (the results file has them all).
MAX_LISTED = 50
SUMMARY_NAME, FIGURE_NAME = "summary.md", "summary.png"


def pareto_front(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Indices of the non-dominated points for larger ``x`` and smaller ``y``, by increasing ``x``.

    A point is dominated when another is at least as good in both and better in one; points equal in
    both are all kept.
    """
    order = np.lexsort((y, -x))  # by x, largest first; equal x by y, smallest first
    front: list[int] = []
    for i in order:
        if not front or y[i] < y[front[-1]] or (y[i] == y[front[-1]] and x[i] == x[front[-1]]):
            front.append(int(i))
    return np.array(front[::-1], dtype=int)


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list | tuple):
        return ",".join(f"{v:g}" for v in value)
    return str(value)


def _table(rows: list[Row], columns: list[str], head: dict[str, str] | None = None) -> list[str]:
    head = head or {}
    lines = ["| " + " | ".join(head.get(c, c) for c in columns) + " |", "|" + "---|" * len(columns)]
    for row in rows[:MAX_LISTED]:
        lines.append("| " + " | ".join(_cell(row.get(c)) for c in columns) + " |")
    if len(rows) > MAX_LISTED:
        lines.append(f"\n... and {len(rows) - MAX_LISTED} more (see the results file).")
    return lines


def groups_of(rows: list[Row]) -> dict[tuple[str, str], list[Row]]:
    """The rows per (variant, vft_translation), in the order they first appear."""
    out: dict[tuple[str, str], list[Row]] = {}
    for row in rows:
        out.setdefault((row["variant"], row["vft_translation"]), []).append(row)
    return out


def front_rows(rows: list[Row]) -> list[Row]:
    """The rows on the Pareto front of X_KEY against Y_KEY (each row must have both), by increasing X_KEY."""
    if not rows:
        return []
    x = np.array([r[X_KEY] for r in rows])
    y = np.array([r[Y_KEY] for r in rows])
    return [rows[i] for i in pareto_front(x, y)]


def pushed_rows(rows: list[Row]) -> list[Row]:
    """The cases that ran with a push and did not diverge (those with a compliance)."""
    return [r for r in rows if r["status"] == "ok" and not r["diverged"] and r.get(X_KEY) is not None]


def settings_of(rows: list[Row], names: list[str]) -> list[Row]:
    """One row per controller setting (the values of ``names``) over its pushes.

    Each holds the setting's values, ``pushes`` (pushed cases that ran), ``diverged`` (cases that
    diverged), the median compliance and the worst relative error per newton over its pushes (None
    without any).
    """
    by: dict[tuple[Any, ...], list[Row]] = {}
    for row in rows:
        if row["status"] == "ok":
            by.setdefault(tuple(row[n] for n in names), []).append(row)
    out = []
    for key, group in by.items():
        pushed = pushed_rows(group)
        x = float(np.median([r[X_KEY] for r in pushed])) if pushed else None
        y = max(r[Y_KEY] for r in pushed) if pushed else None
        diverged = sum(bool(r["diverged"]) for r in group)
        out.append(
            {**dict(zip(names, key, strict=True)), "pushes": len(pushed), "diverged": diverged, X_KEY: x, Y_KEY: y}
        )
    return out


def write_summary(out: Path, spec: Spec, rows: list[Row], results: Path) -> tuple[Path, Path]:
    """Write summary.md and summary.png for the rows (one per case); returns both paths."""
    varying = [name for name, values in spec.grid if len(values) > 1 and name not in GROUP_KEYS]
    setting_names = [name for name in varying if PARAMETERS[name].target != "push"]
    failed = [r for r in rows if r["status"] != "ok"]
    diverged = [r for r in rows if r["status"] == "ok" and r["diverged"]]
    unpushed = [r for r in rows if r["status"] == "ok" and not r["diverged"] and r.get(X_KEY) is None]
    how = (
        f"a sample of {spec.sample_n} of the grid's {spec.n_grid} (seed {spec.sample_seed})"
        if spec.sample_n is not None
        else "the grid's product"
    )
    episode = "the whole task" if spec.tail_s is None else f"until {spec.tail_s:g} s after the push"
    lines = [
        f"# Sweep: {spec.source}",
        "",
        f"{len(rows)} cases ({how}); {len(rows) - len(failed)} ran, {len(failed)} failed, "
        f"{len(diverged)} diverged, {len(unpushed)} without a push. Episodes run {episode}.",
        f"Swept: {', '.join(f'{n} ({len(v)})' for n, v in spec.grid)}. One row per case in `{results.name}`.",
        "",
        "## Pareto front: absolute compliance against relative error",
        "",
        "Per variant and force translation, the cases no other case beats on both: more absolute "
        "compliance (softer to push) and less relative error (the carried object kept), both per newton "
        "of push.",
    ]
    head = {X_KEY: "compliance [mm/N]", Y_KEY: "relative error [mm/N]"}
    groups = groups_of(rows)
    for (variant, translation), group in groups.items():
        front = front_rows(pushed_rows(group))
        n_pushed = len(pushed_rows(group))
        lines += ["", f"### {variant}, {translation}: {len(front)} of {n_pushed} pushed cases on the front", ""]
        if front:
            shown = [{**r, X_KEY: r[X_KEY] * 1e3, Y_KEY: r[Y_KEY] * 1e3} for r in front]
            lines += _table(shown, [X_KEY, Y_KEY, *varying, "case_id"], head)
        if setting_names:
            settings = settings_of(group, setting_names)
            usable = [r for r in settings if r["pushes"] and not r["diverged"]]
            best = front_rows(usable)
            lines += [
                "",
                f"Settings on the front ({len(best)} of {len(settings)}; a setting that diverged under any push is "
                "left out): the median compliance over its pushes against its worst relative error.",
                "",
            ]
            if best:
                shown = [{**r, X_KEY: r[X_KEY] * 1e3, Y_KEY: r[Y_KEY] * 1e3} for r in best]
                worst = {Y_KEY: "worst relative error [mm/N]", X_KEY: "median compliance [mm/N]"}
                lines += _table(shown, [X_KEY, Y_KEY, *setting_names, "pushes"], worst)
    for title, listed, extra in (("Diverged cases", diverged, []), ("Failed cases", failed, ["error"])):
        lines += ["", f"## {title}: {len(listed)}", ""]
        if listed:
            lines += _table(listed, ["case_id", *GROUP_KEYS, *varying, *extra])
    md_path = out / SUMMARY_NAME
    md_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    png_path = out / FIGURE_NAME
    _plot(png_path, groups)
    return md_path, png_path


def _plot(path: Path, groups: dict[tuple[str, str], list[Row]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(dict.fromkeys(v for v, _ in groups))
    fig, axes = plt.subplots(1, len(variants), figsize=(5 * len(variants), 4), squeeze=False)
    for ax, variant in zip(axes[0], variants, strict=True):
        n_diverged, ys = 0, []
        for (v, translation), group in groups.items():
            if v != variant:
                continue
            n_diverged += sum(r["status"] == "ok" and bool(r["diverged"]) for r in group)
            pushed = pushed_rows(group)
            ys += [r[Y_KEY] for r in pushed]
            points = ax.scatter(
                [r[X_KEY] * 1e3 for r in pushed], [r[Y_KEY] * 1e3 for r in pushed], alpha=0.35, s=14, label=translation
            )
            front = front_rows(pushed)
            ax.step(
                [r[X_KEY] * 1e3 for r in front],
                [r[Y_KEY] * 1e3 for r in front],
                where="pre",  # the best relative error reachable at this compliance or more
                color=points.get_facecolor()[0][:3],
                lw=1.5,
                marker="o",
                ms=4,
                label=f"{translation}: Pareto front",
            )
        ax.set_title(f"{variant}" + (f" ({n_diverged} diverged, not shown)" if n_diverged else ""))
        ax.set_xlabel("absolute compliance [mm/N] (more is softer)")
        ax.set_ylabel("relative error [mm/N] (less is better)")
        if ys and min(ys) > 0.0 and max(ys) > 10.0 * min(ys):  # a log scale only where it spans a decade
            ax.set_yscale("log")
        else:
            ax.ticklabel_format(axis="y", useOffset=False)
        ax.ticklabel_format(axis="x", useOffset=False)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
