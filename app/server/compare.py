"""Compare mode: several rigs in lockstep, one controller variant each, all feeling the same push.

``serve --compare rec,biman,entire`` runs one :class:`~app.rig.Rig` per entry. The first is the
session's own rig (the main one: the scene's handles, the API's top-level fields and the switches act
on it); the others follow it. They follow through the session's command handlers, not by watching it:
a reset, a new CMP, play or hold, a scripted push, a load and a fault's stop reach every rig of
``LiveSession.rigs`` in the same handler. Each physics tick :meth:`RigSet.step`

1. steps the main rig, which computes its drag springs' forces at its own links;
2. applies the world force of those springs (and of any constant handle force), per arm, at every
   follower's TCP, and steps the followers, each through its own Rig (the one stepping core);
3. keeps every rig's largest errors during the last push (a live Table I).

So every rig starts from the same state and feels the same scripted push at the same ticks; a drag
is the main rig's spring force, felt by every rig at its TCP. What the rigs publish (their snapshot
states, their history, their run-log rows) is built by app.server.publishing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.control import ControllerConfig, ControlTerms, TermsTable, variant_switches
from app.errors import DivergenceError, InputError
from app.kinematics import ArmKinematics
from app.rig import Rig, SafetyPolicy
from app.robot import ARMS, Robot
from app.server.columns import Column, RunLayout
from app.server.protocol import PushPeaks, RigState
from app.server.publishing import RigsHistory, log_row, rig_errors, rig_state, rig_tcp_m
from app.sim import SensorConfig

#: At most this many rigs in one loop.
MAX_RIGS = 8
#: A push counts as one from its first tick with a force until this long [s] after its last: the errors
#: peak after the force does, and a drag that pauses briefly stays one push.
PUSH_TAIL_S = 1.0
#: The key of the main rig's drag force among a follower's constant handle forces.
DRAG_CLIENT = "main-rig-drag"
#: The separator between a rig's name and a column's name in a compare run log ("biman:e_abs.x").
COLUMN_PREFIX_SEP = ":"


@dataclass(frozen=True)
class RigSpec:
    """One entry of ``--compare``: the rig's name (its variant, numbered when repeated) and variant."""

    name: str
    variant: str


def parse_compare(text: str) -> tuple[RigSpec, ...]:
    """The rigs of a ``--compare`` list, e.g. "rec,biman,entire".

    Raises:
        InputError: an empty entry or more than MAX_RIGS. UnknownNameError: a name that is no variant.
    """
    items = [t.strip() for t in str(text).split(",")]
    if not items or any(not t for t in items):
        raise InputError(f"--compare takes a comma-separated list of variants, e.g. rec,biman,entire; got {text!r}")
    if len(items) > MAX_RIGS:
        raise InputError(f"--compare takes at most {MAX_RIGS} rigs, got {len(items)}")
    specs = []
    for i, variant in enumerate(items):
        variant_switches(variant)  # UnknownNameError naming the variants
        k = items[:i].count(variant)
        specs.append(RigSpec(variant if k == 0 else f"{variant}-{k + 1}", variant))
    return tuple(specs)


def parse_compare_choice(text: str) -> tuple[RigSpec, ...]:
    """A compare list chosen while the demo runs (the page, the scene panel, POST /api/control
    ``{"action": "compare"}``): blank is one rig, out of compare mode (``()``); anything else is
    :func:`parse_compare`'s (with its errors). "none" is a variant (every term off), not "no compare"."""
    return () if not str(text).strip() else parse_compare(text)


def describe_rigs(specs: Sequence[RigSpec]) -> str:
    """The rigs in words: "3 rigs (rec, biman, entire)", or "one rig" out of compare mode."""
    if not specs:
        return "one rig"
    return f"{len(specs)} rig{'s' if len(specs) > 1 else ''} ({', '.join(s.name for s in specs)})"


class _Member:
    """One rig of the set with its one-row terms table and its push peaks."""

    def __init__(self, spec: RigSpec, rig: Rig, table: TermsTable) -> None:
        self.spec = spec
        self.rig = rig
        self.table = table
        self.terms: ControlTerms = table.row(0)
        self.peaks = PushPeaks()
        self.stepped = False  # whether it ticked since its last reset (its terms are its own)

    def tcp_m(self) -> np.ndarray:
        return rig_tcp_m(self.rig)

    def applied_n(self) -> np.ndarray:
        return np.array([self.rig.plant.push_force_n(a) for a in ARMS])


class RigSet:
    """The rigs of compare mode around a session's main rig (see the module docstring).

    Args:
        main, main_table: the session's rig (the first spec's variant) and the table it ticks into (row 0).
        specs: every rig, the main one first.
        robot, sensor: as the session's; each follower gets the main config with its own variant.
    """

    def __init__(
        self,
        main: Rig,
        main_table: TermsTable,
        specs: Sequence[RigSpec],
        robot: Robot,
        sensor: SensorConfig | None = None,
    ) -> None:
        if not 1 <= len(specs) <= MAX_RIGS:
            raise InputError(f"compare mode takes 1 to {MAX_RIGS} rigs, got {len(specs)}")
        self.specs = tuple(specs)
        config: ControllerConfig = main.controller.config
        self.members = [_Member(self.specs[0], main, main_table)]
        for spec in self.specs[1:]:
            rig = Rig(
                robot, main.reference, config.with_variant(spec.variant), sensor, None, SafetyPolicy.LIVE, looping=True
            )
            self.members.append(_Member(spec, rig, TermsTable.zeros(1, robot.n_q)))
        self.rigs: tuple[Rig, ...] = tuple(m.rig for m in self.members)
        self._kin = ArmKinematics(robot)
        self._push_until_s = -math.inf  # plant time until which the current push lasts (with its tail)
        self.pushes = 0
        self.history = RigsHistory(tuple(s.name for s in self.specs), tuple(s.variant for s in self.specs))
        from app.report import PAPER_TABLE_I  # imported here, in the loop process, not by the web side

        self._paper = PAPER_TABLE_I

    @property
    def followers(self) -> list[_Member]:
        return self.members[1:]

    # -- stepping ----------------------------------------------------------------------------------
    def step(self) -> None:
        """One physics tick of every rig: the main one into the session's table (row 0), then the rest.

        Raises:
            DivergenceError: a rig diverged (its name in the message).
        """
        main = self.members[0]
        main.rig.step_into(main.table, 0)
        main.stepped = True
        self._pass_on_drags()
        for m in self.followers:
            try:
                m.rig.step_into(m.table, 0)
            except DivergenceError as exc:
                raise DivergenceError(f"the {m.spec.name} rig diverged: {exc}") from exc
            m.stepped = True
        self._track_push()

    def apply_forces(self) -> None:
        """Every rig's forces for the coming step, set without stepping (while paused): the main rig's
        from its pose, then its drags passed on to the others, as a step does."""
        self.members[0].rig.apply_forces()
        self._pass_on_drags()
        for m in self.followers:
            m.rig.apply_forces()

    def _pass_on_drags(self) -> None:
        """The main rig's drag forces as applied (its last forces.apply) become every other rig's."""
        drag = self._drag_n(self.members[0].rig)
        for m in self.followers:
            constant = m.rig.forces.constant
            for arm, f in zip(ARMS, drag, strict=True):
                if f is None:
                    constant.pop((DRAG_CLIENT, arm), None)
                else:
                    constant[(DRAG_CLIENT, arm)] = f

    def reset(self) -> None:
        """After the session reset its rigs (every one: the handlers do): no rig has ticked since."""
        for m in self.members:
            m.stepped = False

    def forget_pushes(self) -> None:
        """No push seen yet (after the warm-up, whose forces are none of the user's)."""
        self.pushes, self._push_until_s = 0, -math.inf
        for m in self.members:
            m.peaks = PushPeaks()

    @staticmethod
    def _drag_n(main: Rig) -> list[np.ndarray | None]:
        """The main rig's drag force on each arm this tick [N, world]: its springs as applied (clamped)
        and its constant handle forces; None for an arm nobody drags."""
        forces = main.forces
        out: list[np.ndarray | None] = [None] * len(ARMS)
        for (client, arm), f in forces.constant.items():
            if client != DRAG_CLIENT:
                i = ARMS.index(arm)
                prev = out[i]
                out[i] = f.copy() if prev is None else prev + f
        for key, spring in forces.springs.items():
            g = forces.spring_forces.get(key)
            if g is not None:
                prev = out[spring.arm]
                out[spring.arm] = g.copy() if prev is None else prev + g
        return out

    def events(self) -> list[tuple[str, str]]:
        """The followers' safety-stop and resume events since the last call, named by rig."""
        out = []
        for m in self.followers:
            out += [(kind, f"{m.spec.name} rig: {message}") for kind, message in m.rig.events]
            m.rig.events.clear()
        return out

    def _track_push(self) -> None:
        """Update every rig's largest errors while a push lasts (a new push starts its rows at zero).

        Plain floats (it runs every tick of a push, for every rig); the force is the main rig's, which
        every rig feels (the drag's at the TCP, the same scripted push)."""
        main = self.members[0].rig
        t = main.plant.t_s
        if not main.forces.active and t > self._push_until_s:
            return
        applied = max(math.hypot(*main.plant.push_force_n(a).tolist()) for a in ARMS)
        if applied > 0.0:
            if t > self._push_until_s:  # a new push
                self.pushes += 1
                for m in self.members:
                    m.peaks = PushPeaks()
            self._push_until_s = t + PUSH_TAIL_S
        if t > self._push_until_s:
            return
        for m in self.members:
            e_abs, e_rel, hands = rig_errors(m.terms, m.rig.plant.tcp_m())
            p = m.peaks
            m.peaks = PushPeaks(
                max(p.e_abs_max_m, e_abs),
                max(p.e_rel_max_m, e_rel),
                max(p.hand_distance_error_max_m, abs(hands)),
                max(p.applied_max_n, applied),
            )

    # -- outputs (app.server.publishing builds them) -----------------------------------------------
    def states(self) -> tuple[RigState, ...]:
        """Every rig for the snapshot, the main one first."""
        return tuple(
            rig_state(m.spec.name, m.rig, m.terms if m.stepped else None, m.peaks, self.pushes, self._paper)
            for m in self.members
        )

    def append_history(self, t_s: float) -> None:
        """One row of every rig's errors (zeros for a rig that has not ticked since its reset)."""
        self.history.append(
            t_s,
            [
                rig_errors(m.terms, m.rig.plant.tcp_m()) if m.stepped else (0.0, 0.0, 0.0)
                for m in self.members
            ],
        )

    def columns(self, layout: RunLayout) -> tuple[Column, ...]:
        """A compare run log's columns: the main rig's as in any run log, then every follower's, prefixed
        by its name."""
        return layout.columns + tuple(
            Column(f"{m.spec.name}{COLUMN_PREFIX_SEP}{c.name}", c.unit, f"{m.spec.name} rig: {c.description}")
            for m in self.followers
            for c in layout.columns
        )

    def log_values(self, layout: RunLayout, episode: int, t_s: float) -> list[np.ndarray]:
        """The followers' parts of a run-log row at recording time t_s [s] (their columns' order)."""
        return [layout.row(log_row(m.rig, episode, self._kin, m.terms, t_s).values()) for m in self.followers]

    def describe(self) -> list[dict[str, str]]:
        """The rigs as a run's metadata lists them (the main rig's columns have no prefix)."""
        return [
            {
                "name": m.spec.name,
                "variant": m.spec.variant,
                "prefix": "" if i == 0 else m.spec.name + COLUMN_PREFIX_SEP,
            }
            for i, m in enumerate(self.members)
        ]
