"""Shared fixtures. What is slow to make (robots, learned CMPs, a running ``serve``) is made once per session.

Robots and references:
    robot, robot_unloaded, robot_redundant   Robot() (2.5 kg), with no load, with 7-joint arms
    kin                                      ArmKinematics(robot)
    short_cmp, short_reference               a CMP learned for an 8 s task (learn_cmp: CMP, StiffRun), its Reference
    learned_cmp                              the demo's CMP: the 20 s task at 2.5 kg (what ``serve`` learns)
Data folders:
    learned_data     a data folder holding learned_cmp as ``serve`` stores it; shared, so never write into it
    data_copy        a copy of learned_data of the test's own (tmp_path / "data"), to write into or break
Servers (tests/serving.py has the helpers: ready_server, wait_until, wait_ticks, api_tick, HANG_S):
    shared_server    one ``serve`` subprocess on a copy of learned_data for every test that does not need
                     isolation: leave it as you found it (switches, gains, playing, no recording). A test
                     that kills, fills or corrupts a server starts its own with ``ready_server(data_copy, ...)``.
                     It runs while consecutive test files of a worker use it, and stops between a file that
                     uses it and one that does not (SharedServer).
Workers: the suite runs on two pytest-xdist workers (pyproject's addopts, ``--dist loadgroup``) with one
group per file (pytest_collection_modifyitems below), so each file runs in one worker and its module
fixtures are made once, except that every file that drives Chromium is in one group, "browser": two
Chromiums rendering WebGL in software at once, each beside a server of its own, are where a loaded machine
failed the suite. A session fixture is made once per worker that needs it. ``-n 0`` runs everything in
one process.
Timing: a test waits in the loop's own time (its tick counter: wait_ticks, or /api/state ``tick``) with
HANG_S as a wall-clock ceiling that only catches a hang; figures that must be fast are benchmarks
(``@pytest.mark.benchmark``, deselected by default), never assertions.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
import serving
from serving import Served, ready_server

from app.cmp import CMP
from app.cmp.store import cmp_filename
from app.control import Reference, reference_from_cmp
from app.kinematics import ArmKinematics
from app.learning import LearnConfig, StiffRun, learn_cmp
from app.robot import Robot, RobotConfig
from app.trajectory import TaskSpec


@pytest.fixture(scope="session")
def robot() -> Robot:
    return Robot()


@pytest.fixture(scope="session")
def robot_unloaded() -> Robot:
    return Robot(RobotConfig(load_kg=0.0))


@pytest.fixture(scope="session")
def robot_redundant() -> Robot:
    return Robot(RobotConfig(redundant=True))


@pytest.fixture(scope="session")
def kin(robot: Robot) -> ArmKinematics:
    return ArmKinematics(robot)


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(7)


SHORT_TASK_S = 8.0


@pytest.fixture(scope="session")
def short_cmp(robot: Robot) -> tuple[CMP, StiffRun]:
    """A CMP learned on the real plant for an 8 s version of the task (the pipeline as in the paper)."""
    return learn_cmp(robot, LearnConfig(task=TaskSpec(duration_s=SHORT_TASK_S)))


@pytest.fixture(scope="session")
def short_reference(robot: Robot, short_cmp: tuple[CMP, StiffRun]) -> Reference:
    return reference_from_cmp(robot, short_cmp[0])


@pytest.fixture(scope="session")
def learned_cmp(robot: Robot) -> CMP:
    """The demo's CMP (the 20 s task at the default load), learned on the plant once per session."""
    cmp, _ = learn_cmp(robot, LearnConfig())
    return cmp


@pytest.fixture(scope="session")
def learned_data(tmp_path_factory: pytest.TempPathFactory, robot: Robot, learned_cmp: CMP) -> Path:
    """A data folder with learned_cmp stored as ``serve`` stores it (so a server started on it learns nothing).

    Shared by the whole session: copy it (data_copy) before writing.
    """
    folder = tmp_path_factory.mktemp("learned-data")
    learned_cmp.save(folder / cmp_filename(robot.config.load_kg, robot.config.redundant))
    return folder


@pytest.fixture()
def data_copy(learned_data: Path, tmp_path: Path) -> Path:
    """A copy of learned_data of this test's own, to write into or to break."""
    return Path(shutil.copytree(learned_data, tmp_path / "data"))


class SharedServer:
    """The session's shared ``serve``, started when a test file needs it and stopped when the next file of this
    worker does not (pytest_runtest_teardown below): an idle server's 1 kHz loop costs a sixth of a core,
    which the tests of the rest of the session need. Each start is on a fresh copy of learned_data."""

    def __init__(self, learned_data: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
        self._learned_data, self._tmp_path_factory = learned_data, tmp_path_factory
        self._running: tuple[ExitStack, Served] | None = None

    def get(self) -> Served:
        if self._running is None:
            tmp = self._tmp_path_factory.mktemp("shared-server")
            data = Path(shutil.copytree(self._learned_data, tmp / "data"))
            stack = ExitStack()
            served = stack.enter_context(ready_server(data, tmp / "server.log"))
            self._running = (stack, served)
        return self._running[1]

    def stop(self) -> None:
        if self._running is not None:
            stack, self._running = self._running[0], None
            stack.close()


SHARED_SERVER = pytest.StashKey[SharedServer]()


@pytest.fixture(scope="session")
def shared_server_manager(
    learned_data: Path, tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest
) -> Iterator[SharedServer]:
    manager = SharedServer(learned_data, tmp_path_factory)
    request.config.stash[SHARED_SERVER] = manager
    try:
        yield manager
    finally:
        manager.stop()
        del request.config.stash[SHARED_SERVER]


@pytest.fixture(scope="module")
def shared_server(shared_server_manager: SharedServer) -> Served:
    """One ``serve`` on a copy of learned_data, shared by every test that leaves it as it found it (while
    consecutive tests of a worker use it, the same process)."""
    return shared_server_manager.get()


@pytest.hookimpl(trylast=True)  # after pytest's own teardown, which ends the module fixtures that use it
def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None) -> None:
    """Stop the shared server after a module's last test unless the next module's first test uses it (within a
    module it runs on: its tests hold it through the module-scoped shared_server)."""
    manager = item.config.stash.get(SHARED_SERVER, None)
    if manager is None:
        return
    if nextitem is None:
        manager.stop()
        return
    module, next_module = getattr(item, "module", None), getattr(nextitem, "module", None)
    if next_module is not module and "shared_server" not in getattr(nextitem, "fixturenames", ()):
        manager.stop()


#: The xdist group of every test file that drives Chromium (one that imports serving.chromium).
BROWSER_GROUP = "browser"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """One xdist group per test file, and one for all the files that drive Chromium (see Workers above)."""
    for item in items:
        module = getattr(item, "module", None)
        browser = module is not None and getattr(module, "chromium", None) is serving.chromium
        item.add_marker(pytest.mark.xdist_group(BROWSER_GROUP if browser else item.nodeid.split("::")[0]))
