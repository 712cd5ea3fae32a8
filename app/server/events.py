"""The words of the session's events (what the landing page and the scene list) and of a run log's events.

One function per kind of event, used by the live session (app.server.session) as things happen and
by app.server.export when it reads the same events back from a run log's columns, so both say the
same thing.
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from app.control import Gains, Switches, variant_of

SWITCH_NAMES: tuple[str, ...] = Switches._fields


def switch_message(name: str, on: bool) -> str:
    return f"{name} {'on' if on else 'off'}"


def switches_message(before: Switches, after: Switches) -> str:
    """E.g. "tau_biman on (variant biman)"; "switches unchanged (variant entire)" when nothing changed."""
    changed = [switch_message(n, bool(a)) for n, b, a in zip(SWITCH_NAMES, before, after, strict=True) if b != a]
    variant = variant_of(after)
    return f"{', '.join(changed) or 'switches unchanged'} ({f'variant {variant}' if variant else 'no paper variant'})"


def gain_message(name: str, before: float, after: float) -> str:
    return f"{name} {before:g} -> {after:g}"


def gains_message(before: Gains, after: Gains) -> str:
    """The gains that changed, e.g. "K_rel_pos_n_per_m 2000 -> 1000"."""
    names = [f.name for f in fields(Gains) if getattr(before, f.name) != getattr(after, f.name)]
    return ", ".join(gain_message(n, getattr(before, n), getattr(after, n)) for n in names) or "gains unchanged"


def translation_message(before: str, after: str) -> str:
    return f"tau_vft translates {before} -> {after}"


def push_message(arm: str, direction: np.ndarray, peak_n: float, start_s: float, duration_s: float) -> str:
    d = ", ".join(f"{v:.2g}" for v in direction)
    return f"scripted push on the {arm} arm: {peak_n:g} N peak along ({d}), in {start_s:g} s, for {duration_s:g} s"


def push_flag_message(arm: str, on: bool) -> str:
    return f"scripted push on the {arm} arm" + ("" if on else " ended")


def drag_message(arm: str, on: bool, peak_n: float | None = None) -> str:
    """A drag starting or ending (with its peak force when known)."""
    text = f"drag on the {arm} arm" + ("" if on else " ended")
    return text if peak_n is None else f"{text} (peak {peak_n:.1f} N)"
