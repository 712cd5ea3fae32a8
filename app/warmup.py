"""Compiling the live loop's tick ahead of time, in two processes of their own, while ``serve`` learns its CMP.

On a first start (an empty numba cache) the control law compiles in the loop process when it ticks for
the first time, after the CMP was learned: the two wait for each other although neither needs the
other. The tick's machine code depends only on the types of what it is given, not on the CMP, so
:func:`compile_live_tick` builds a stand-in reference of the same array types (the home posture, at
rest) and ticks the controller and the plant once; numba writes what it compiled to its cache, from
which the loop process then loads it in a second. Nothing of the stand-in is used afterwards.

numba compiles one function at a time, so :class:`TickCompiler` uses both cores: one process compiles
the law's terms built on the damped pseudo-inverse (:func:`compile_solver_terms`, numba's LAPACK
wrappers under them) and the orientation hold (:func:`compile_hold_term`), the other the task
kinematics, the law's small terms, the speed checks and the plant's terms (:func:`compile_kinematics`,
:func:`compile_small_terms`, :func:`compile_speed_checks`, :func:`compile_plant_terms`), then runs
:func:`compile_live_tick`, which waits for the first part once its rig stands, finds every callee in the
cache and compiles the tick's own body. The split keeps the first busy until the second reaches the
tick, the one step that nothing runs beside (about a quarter of the whole). Each numba function has cache files of its
own, and no function is compiled by both parts. The CMP's learning, in the server's process, uses the
same kinematics and pseudo-inverse: it waits for them (:meth:`TickCompiler.wait_for_kinematics`) and
loads them from the cache instead of compiling them a third time beside the two processes. On a machine
with two cores it also waits for the first part to end (:meth:`TickCompiler.wait_for_a_free_core`): it
then learns on the core that the tick's last step leaves idle, instead of slowing both parts beside them.

On a machine whose cache is warm the processes would only load the cached code, which still costs two
interpreters and their imports (about 4 s of a start, and a core each): so the tick's part, once it has
compiled, leaves a stamp beside numba's cache (:func:`warm_stamp`) naming this source tree, and a start
that finds its stamp starts no process at all. Any change to a file of the package, to numba's version or
to its cache folder changes the stamp's name; a stamp that lies (a cache deleted by hand but not its
folder) costs only speed: the loop process then compiles what it misses itself.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

#: The stand-ins' joints per arm: the compiled code depends on the arrays' types, not on their sizes.
STAND_IN_N_ARM = 6


def compile_live_tick(redundant: bool = False, before_tick: Callable[[], object] = lambda: None) -> None:
    """Tick a controller and a plant once, so that everything a live tick runs is in numba's cache.

    The stand-in reference is build_reference's output for two samples of the home posture, so it has
    the array types of any reference (held ones included); the plant is pushed at a point off the
    flange and dragged by a spring, which compiles the push's wrench and the springs' forces too.
    before_tick is called once the rig stands, before its tick.
    """
    from app.control import TermsTable, build_reference
    from app.kinematics import ArmKinematics
    from app.rig import HANDLE_STIFFNESS_N_PER_M, Rig, SafetyPolicy, tcp_handle_point
    from app.robot import ARMS, Robot, RobotConfig

    robot = Robot(RobotConfig(redundant=redundant))
    dt_s = float(robot.mj_model.opt.timestep)
    q = np.tile(robot.q_home, (2, 1))
    zero = np.zeros_like(q)
    reference = build_reference(ArmKinematics(robot), np.array([0.0, dt_s]), q, zero, zero, zero)
    rig = Rig(robot, reference, policy=SafetyPolicy.LIVE)  # the live loop's own tick: every compiled part of it
    rig.plant.set_push(ARMS[0], np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 0.01]))
    body, point = tcp_handle_point(robot, ARMS[1])  # and a drag spring (its compiled forces)
    rig.forces.set_spring("warm-up", body, point, (0.0, 0.0, 1.0), HANDLE_STIFFNESS_N_PER_M)
    before_tick()
    rig.step_into(TermsTable.zeros(1, robot.n_q), 0)
    rig.plant.absolute_pose()  # the snapshot's, called from Python


def _stand_ins() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Two TCP Jacobians (6, n), a task Jacobian (12, 2 n), a vector (n,) and a 3-vector, of the tick's types
    (C-ordered float64: the tick passes C-ordered copies, see laws.control_tick), with values that make no
    matrix singular."""
    rng = np.random.default_rng(21)
    n = STAND_IN_N_ARM
    J_1, J_2 = rng.standard_normal((6, n)), rng.standard_normal((6, n))
    return J_1, J_2, rng.standard_normal((12, 2 * n)), rng.standard_normal(n), rng.standard_normal(3)


def compile_solver_terms(on_pseudo_inverse: Callable[[], object] = lambda: None) -> None:
    """Part one: the law's terms built on damped_pinv_solve, called as the tick calls them; on_pseudo_inverse
    is called once damped_pinv_solve itself is in the cache (the CMP's learning waits for it)."""
    from app.control.laws import aligned_translation, external_wrench, nullspace_posture_torque
    from app.linalg import SIGMA_MIN

    J_1, J_2, J, v, _ = _stand_ins()
    external_wrench(J_1, v, SIGMA_MIN)
    on_pseudo_inverse()
    aligned_translation(J_1, J_2, v, v.copy(), SIGMA_MIN, np.zeros(6), 0.5)
    w = np.concatenate((v, v))
    nullspace_posture_torque(J, 1.0, 1.0, w, w, SIGMA_MIN)


def compile_hold_term() -> None:
    """The orientation hold tau_hold (a user of damped_pinv_solve: the solvers' part compiles it after
    that, while the tick's part compiles the kinematics and the small terms)."""
    from app.control.laws import orientation_hold_torque
    from app.linalg import SIGMA_MIN

    J_1, J_2, _, _, v3 = _stand_ins()
    orientation_hold_torque(J_1, J_2, v3, v3, v3, v3, v3, SIGMA_MIN)


def compile_kinematics() -> None:
    """Part two, first: the task kinematics (the tick's and the CMP learning's, app.kinematics)."""
    from app.kinematics import (
        TaskTarget,
        TcpState,
        desired_task_velocity,
        task_error_into,
        task_jacobian,
        task_pose,
        tcp_from_joint,
    )

    J_1, J_2, _, _, v3 = _stand_ins()
    # as the tick reads the TCPs off pinocchio's Data: its joint Jacobians and rotations are column-major views
    R_joint = np.asfortranarray(np.eye(3))
    tcp_from_joint(np.asfortranarray(np.hstack((J_1, J_2))), 0, STAND_IN_N_ARM, v3, R_joint, v3, np.eye(3))
    tcp = TcpState(v3, np.eye(3), J_1)
    pose = task_pose(tcp, tcp._replace(J=J_2))
    task_jacobian(J_1, J_2)
    target = TaskTarget(v3, np.eye(3), v3, np.eye(3), np.zeros(6), v3, v3)
    task_error_into(np.zeros((1, 12))[0], pose, target)
    desired_task_velocity(pose, target)


def compile_small_terms() -> None:
    """Part two, then: the law's terms that need no pseudo-inverse, called as the tick calls them (those that
    write into the table, into a row of one: a row's type is the tick's)."""
    from app.control.laws import (
        expected_load_torque,
        filtered_acceleration,
        joint_impedance_into,
        load_lever,
        rigid_body_torque_into,
        saturate_into,
        symmetric_task_torque_into,
        virtual_force_translation_into,
    )
    from app.linalg import add_into, copy_into

    J_1, J_2, J, v, v3 = _stand_ins()
    w = np.concatenate((v, v))
    row = np.zeros((1, w.shape[0]))[0]
    M = J.T @ J
    rigid_body_torque_into(row, M, w, w)
    joint_impedance_into(row, 1.0, w, w, w, w, w)
    filtered_acceleration(np.zeros(1 + 2 * w.shape[0]), w, 0.5, 0.001)
    symmetric_task_torque_into(row, J, np.ones(12), np.ones(12), np.ones(12), np.ones(12), w)
    virtual_force_translation_into(row, J_1, J_2, np.ones(6), np.ones(6))
    expected_load_torque(J_1, np.eye(3), np.ones(6), v3)
    load_lever(v3, v3)
    saturate_into(row, np.ones_like(w))
    copy_into(row, w)
    add_into(row, w)


def compile_plant_terms() -> None:
    """The plant's and the force inputs' compiled functions: a drag spring on body 1, a push."""
    from app.rig import spring_forces_n
    from app.sim import push_wrench

    _, _, _, _, v3 = _stand_ins()
    xmat = np.tile(np.eye(3).ravel(), (2, 1))
    spring_forces_n(np.zeros((2, 3)), xmat, np.ones(1, int), np.zeros((1, 3)), np.ones((1, 3)), np.ones(1),
                    np.zeros(1, int), np.zeros((2, 3)), 100.0, 200.0)  # fmt: skip
    push_wrench(v3, v3, v3, np.zeros(6))


def compile_speed_checks() -> None:
    """The safety policies' per-tick speed checks, which the Rig's constructor looks up (compiled_for)."""
    from app.rig import fastest_joint_speed, joint_over_limit

    v = _stand_ins()[3]
    joint_over_limit(v, np.ones_like(v))
    fastest_joint_speed(v)


#: The package's folder: its sources name the stamp, its __pycache__ holds it when NUMBA_CACHE_DIR is not set.
PACKAGE_DIR = Path(__file__).resolve().parent


def warm_stamp(redundant: bool) -> Path:
    """The file whose presence says that numba's cache holds this source tree's live tick.

    Its name hashes every file of the package (path, size, modification time), the Python, numpy and
    numba versions, NUMBA_CACHE_DIR and the arm model; it lies in NUMBA_CACHE_DIR, else in the package's
    __pycache__, where numba caches the law (deleting that folder deletes the stamp with the cache).
    """
    key = hashlib.sha256()
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        st = path.stat()
        key.update(f"{path.relative_to(PACKAGE_DIR)}:{st.st_size}:{st.st_mtime_ns};".encode())
    cache_dir = os.environ.get("NUMBA_CACHE_DIR", "")
    versions = (sys.version, metadata.version("numpy"), metadata.version("numba"), cache_dir)
    key.update(repr((versions, redundant)).encode())
    folder = Path(cache_dir) if cache_dir else PACKAGE_DIR / "__pycache__"
    return folder / f"bimanual-cmp-tick-{key.hexdigest()[:24]}.stamp"


def leave_warm_stamp(redundant: bool) -> None:
    """After a compilation that succeeded: the stamp, written whole (or not at all, e.g. a read-only folder)."""
    stamp = warm_stamp(redundant)
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        partial = stamp.with_suffix(f".{os.getpid()}.partial")
        partial.write_text("numba's cache holds the live tick of this source tree (app.warmup)\n")
        partial.replace(stamp)
    except OSError:
        pass  # the next start compiles again: only slower


def compile_part(part: str, redundant: bool, kinematics: Any, solver: Any, solver_done: Any, tick_done: Any) -> None:
    """One of TickCompiler's processes: ``part`` "solvers" (compile_solver_terms) or "tick" (the rest).

    kinematics, solver: events set once the task kinematics, resp. the pseudo-inverse, are in the cache;
    solver_done: set when the "solvers" part ended (also if it failed: the tick then compiles what is missing);
    tick_done: set once the tick's part compiled everything and left its stamp (before its process exits,
    which took half a second more: numba's and LLVM's teardown).
    """
    if part == "solvers":
        try:
            compile_solver_terms(solver.set)
            compile_hold_term()  # for balance: the other part has more to do before the tick
        finally:
            solver.set()
            solver_done.set()
        return
    try:
        compile_kinematics()
    finally:
        kinematics.set()
    compile_small_terms()
    compile_speed_checks()
    compile_plant_terms()
    solver.wait(600.0)  # the stand-in reference needs the pseudo-inverse (build_reference)
    # once the rig stands (its context's constructor compiled), the tick waits for the other part's terms
    compile_live_tick(redundant, lambda: solver_done.wait(600.0))
    leave_warm_stamp(redundant)  # every part is in the cache: the other's too (the tick waited for it)
    tick_done.set()


def usable_cores() -> int:
    """The processors this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@dataclass
class TickCompiler:
    """Two background processes compiling the live tick (start them, then ``wait`` before the loop starts)."""

    redundant: bool = False
    started_wall: float = field(default_factory=time.monotonic)
    _procs: tuple[Any, ...] = ()
    _events: tuple[Any, ...] = ()
    #: whether start found the tick in the cache already (warm_stamp) and so started nothing
    cached: bool = False

    def start(self) -> TickCompiler:
        self.started_wall = time.monotonic()
        if warm_stamp(self.redundant).exists():
            self.cached = True
            return self
        ctx = mp.get_context("spawn")  # no fork of a threaded server
        self._events = (ctx.Event(), ctx.Event(), ctx.Event(), ctx.Event())  # kinematics, solver, solver/tick done
        self._procs = tuple(
            ctx.Process(
                target=compile_part, args=(part, self.redundant, *self._events), name=f"compile-{part}", daemon=True
            )
            for part in ("solvers", "tick")
        )
        for proc in self._procs:
            proc.start()
        self.started_wall = time.monotonic()
        return self

    @property
    def running(self) -> bool:
        return any(proc.is_alive() for proc in self._procs)

    def wait_for_kinematics(self, timeout_s: float = 120.0) -> bool:
        """Wait until the task kinematics and the pseudo-inverse are in numba's cache (what the CMP's learning
        compiles otherwise), or until both processes ended; whether they are."""
        if self.cached:
            return True
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(event.is_set() for event in self._events[:2]):
                return True
            if not self.running:
                return False
            time.sleep(0.05)
        return False

    def wait_for_a_free_core(self, timeout_s: float = 600.0) -> None:
        """On a machine with fewer cores than these processes and the caller, wait until one has ended (the
        solvers' part ends first; the tick's part then compiles the tick alone, a core left idle).

        On two cores the CMP's learning beside both processes slowed both, and the tick waits for both:
        learning once the first has ended made the first start 1.5-2 s sooner.
        """
        if self.cached or not self._events or usable_cores() > len(self._procs):
            return
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.running and not self._events[2].wait(0.05):
            pass

    def wait(self, timeout_s: float = 600.0) -> bool:
        """Wait until the compilation ended; whether it succeeded (if not, the loop compiles for itself)."""
        if self.cached:
            return True
        if not self._procs:
            return False
        deadline = time.monotonic() + timeout_s
        tick_done = self._events[3]
        # the tick's part sets tick_done when all is in the cache (its process exits after); a part that failed
        # ends without it
        while time.monotonic() < deadline and not tick_done.wait(0.05):
            if not self._procs[-1].is_alive():
                break
        if tick_done.is_set():
            return True  # the processes end by themselves (daemons: with the server at the latest)
        self.stop()  # any still compiling after timeout_s
        return False

    def stop(self) -> None:
        """End both processes (a server that does not start); what they put in numba's cache stays valid."""
        for proc in self._procs:
            if proc.is_alive():
                proc.terminate()
        for proc in self._procs:
            proc.join(5.0)

    def elapsed_s(self) -> float:
        return time.monotonic() - self.started_wall
