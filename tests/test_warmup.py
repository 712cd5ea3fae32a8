"""The first start: what app.warmup compiles ahead is everything a live session's tick needs.

Two facts make the claim, each checked on the suite's own numba cache (so neither pays for a cold
compile, which takes minutes on a loaded machine): in one process, a session after
``compile_live_tick`` adds no compiled version of any of our functions (warm-up covers every type the
session ticks with, whatever the cache held); and a fresh process, on the cache the warm-up left,
compiles nothing of ours (all of it is cached, none compiled per process).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from serving import HANG_S, REPO

from app import warmup

#: Builds a live session on the stored CMP of a data folder (argv[1]) and warms it up (its first ticks,
#: playing and held). With argv[2] == "after-warm-up" it first runs app.warmup's compile_live_tick and
#: prints every version of our functions the session then added (compiled or loaded from the cache);
#: otherwise it prints every function numba compiled (a cache miss). Each as [module, name, types].
SESSION_SCRIPT = """
import json, sys
from pathlib import Path
from numba.core import dispatcher, event
from app.family import cmp_for_load
from app.server.runlog import RunStore
from app.server.session import LiveSession
from app.warmup import compile_live_tick

folder, mode = Path(sys.argv[1]), sys.argv[2]
robot, chosen = cmp_for_load(2.5, False, folder)
seen = []

def name(disp, signature):
    return [disp.py_func.__module__, disp.py_func.__qualname__, str(signature)]

if mode == "after-warm-up":
    compile_live_tick()
    add_overload = dispatcher.Dispatcher.add_overload

    def recorded(self, cres):
        seen.append(name(self, cres.signature))
        add_overload(self, cres)

    dispatcher.Dispatcher.add_overload = recorded
else:
    class Seen(event.Listener):
        def on_start(self, ev): pass
        def on_end(self, ev):
            seen.append(name(ev.data["dispatcher"], ev.data["args"]))

    event.register("numba:compile", Seen())
live = LiveSession(robot, chosen.cmp, RunStore(folder / "runs"))
live.warm_up()
print(json.dumps(seen))
"""


def session_adds(data: Path, mode: str) -> list[str]:
    """What a session's warm-up added of our code (SESSION_SCRIPT in ``mode``), as "module.name(types)"."""
    out = subprocess.run(
        [sys.executable, "-c", SESSION_SCRIPT, str(data), mode],
        cwd=REPO,
        check=True,
        timeout=HANG_S,
        capture_output=True,
        text=True,
    )
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    # (numba compiles structref's constructor of the tick's context in every process: its own code, not ours)
    return [f"{module}.{name}{types}" for module, name, types in seen if (module or "").startswith("app.")]


@pytest.mark.slow
def test_a_session_after_the_warm_up_compiles_none_of_the_law(data_copy: Path) -> None:
    added = session_adds(data_copy, "after-warm-up")
    assert added == [], f"a session needed versions app.warmup did not build: {added}"
    compiled = session_adds(data_copy, "fresh")  # on the cache the warm-up just filled
    assert compiled == [], f"compiled again in a new process (not cached): {compiled}"


#: Runs the live tick with control_tick replaced by an uncached copy of it (so that numba types its body
#: and asks every callee for its version), then app.warmup's parts (what TickCompiler's two processes
#: compile before the tick). Prints the versions of our functions that this process then has for a literal
#: argument ([name, types] each), then every version the parts asked for that the tick had not: [module,
#: name, types] each.
PARTS_SCRIPT = """
import json
import sys
from numba import njit
from numba.core import dispatcher
import app.control.controller as controller
from app import warmup

controller.control_tick = njit(controller.control_tick.py_func)
warmup.compile_live_tick()
new = []
compile_for_args = dispatcher.Dispatcher._compile_for_args

def noted(self, *args, **kws):  # a call from Python of a version this process does not have yet
    if (self.py_func.__module__ or "").startswith("app."):
        types = tuple(self.typeof_pyval(a) for a in args)
        new.append([self.py_func.__module__, self.py_func.__qualname__, str(types)])
    return compile_for_args(self, *args, **kws)

dispatcher.Dispatcher._compile_for_args = noted
warmup.compile_solver_terms()
warmup.compile_kinematics()
warmup.compile_small_terms()
warmup.compile_plant_terms()
warmup.compile_speed_checks()
warmup.compile_hold_term()
compiled = {  # every compiled function of the package that this process has (loaded or compiled)
    id(d): d for name, module in list(sys.modules.items()) if name.startswith("app.")
    for d in vars(module).values() if isinstance(d, dispatcher.Dispatcher)
}
literal = [  # a version for a literal argument (say tcp_from_joint(J, 0, ...)) is compiled besides the int64 one
    [d.py_func.__qualname__, str(sig)] for d in compiled.values() for sig in d.signatures
    if any("Literal" in str(t) for t in sig)
]
print(json.dumps(literal))
print(json.dumps(new))
"""


@pytest.mark.slow
def test_the_warm_up_parts_build_only_versions_the_tick_uses() -> None:
    """Each stand-in call of TickCompiler's parts has the types the live tick calls that function with:
    else a part compiles a version nobody uses, and the tick's part the real one after its wait."""
    out = subprocess.run(
        [sys.executable, "-c", PARTS_SCRIPT], cwd=REPO, check=True, timeout=HANG_S, capture_output=True, text=True
    )
    *_, literal, new = (json.loads(line) for line in out.stdout.strip().splitlines())
    learning = ["app.kinematics", "desired_task_velocity"]  # the CMP learning's (solve_ik_trajectory), not the tick's
    assert [v[:2] for v in new] == [learning], f"the parts built versions the tick does not use: {new}"
    assert literal == [], f"the tick compiled versions of its own for literal arguments: {literal}"


def test_a_stamp_names_the_source_tree_the_arms_and_the_cache_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    package = tmp_path / "package"
    (package / "sub").mkdir(parents=True)
    (package / "a.py").write_text("x = 1\n")
    (package / "sub" / "b.py").write_text("y = 2\n")
    monkeypatch.setattr(warmup, "PACKAGE_DIR", package)
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    first = warmup.warm_stamp(False)
    assert first.parent == package / "__pycache__"  # beside numba's own cache of the package
    assert warmup.warm_stamp(False) == first
    assert warmup.warm_stamp(True) != first  # the 7-joint arms compile other versions
    (package / "sub" / "b.py").write_text("y = 22\n")  # any source changed
    assert warmup.warm_stamp(False) != first
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    assert warmup.warm_stamp(False).parent == tmp_path / "cache"


def test_a_start_that_finds_its_stamp_starts_no_process_and_one_without_compiles(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    warmup.leave_warm_stamp(False)
    assert warmup.warm_stamp(False).exists()
    cached = warmup.TickCompiler(redundant=False).start()
    assert cached.cached and cached._procs == () and not cached.running
    assert cached.wait_for_kinematics(0.0) and cached.wait(0.0)
    compiling = warmup.TickCompiler(redundant=True).start()  # no stamp for these arms: the two processes
    try:
        assert not compiling.cached and len(compiling._procs) == 2
    finally:
        compiling.stop()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "a-file" / "cache"))
    (tmp_path / "a-file").write_text("")
    warmup.leave_warm_stamp(False)  # a folder that cannot be made: no stamp, and no error
    assert not warmup.warm_stamp(False).exists()


class StandInProcess:
    """What TickCompiler asks of its processes (is_alive, terminate, join), without a process."""

    def __init__(self) -> None:
        self.alive = True

    def is_alive(self) -> bool:
        return self.alive

    def terminate(self) -> None:
        self.alive = False

    def join(self, timeout: float | None = None) -> None:
        pass


def stand_in_compiler() -> tuple[warmup.TickCompiler, list[StandInProcess]]:
    import threading

    procs = [StandInProcess(), StandInProcess()]
    compiler = warmup.TickCompiler()
    compiler._procs = tuple(procs)
    compiler._events = tuple(threading.Event() for _ in range(4))
    return compiler, procs


def test_on_two_cores_the_learning_waits_for_the_first_part_and_on_more_it_does_not(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import threading

    compiler, _ = stand_in_compiler()
    solvers_done = compiler._events[2]
    monkeypatch.setattr(warmup, "usable_cores", lambda: 3)
    compiler.wait_for_a_free_core(timeout_s=HANG_S)  # a third core: at once
    assert not solvers_done.is_set()

    monkeypatch.setattr(warmup, "usable_cores", lambda: 2)
    returned = threading.Event()
    waiter = threading.Thread(target=lambda: (compiler.wait_for_a_free_core(timeout_s=HANG_S), returned.set()))
    waiter.start()
    assert not returned.wait(0.3)  # still waiting: the solvers' part has not ended
    solvers_done.set()
    waiter.join(HANG_S)
    assert returned.is_set()


def test_the_compilation_is_done_when_the_tick_part_says_so_not_when_its_process_exits() -> None:
    compiler, procs = stand_in_compiler()
    compiler._events[3].set()  # the tick's part has left its stamp; its process still tears down
    assert compiler.wait(timeout_s=HANG_S) is True
    assert all(p.alive for p in procs)  # not ended by the server: they exit by themselves

    compiler, procs = stand_in_compiler()
    procs[-1].alive = False  # the tick's part died without saying it is done
    assert compiler.wait(timeout_s=HANG_S) is False
    assert not any(p.alive for p in procs)  # the other is stopped
