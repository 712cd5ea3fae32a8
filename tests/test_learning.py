"""Learning a CMP on the plant, executing it compliantly, storing it, generalizing it over loads."""

from __future__ import annotations

import numpy as np
import pytest

from app.cmp import CMP, CMPGeneralizer
from app.cmp.store import cmp_filename, data_dir
from app.control import ControllerConfig, reference_from_cmp
from app.errors import StorageError
from app.experiment import run_episode
from app.learning import LearnConfig, learn_cmp, load_or_learn
from app.robot import Robot, RobotConfig
from app.trajectory import TaskSpec


def tracking_max_m(robot: Robot, cmp: CMP, variant: str) -> tuple[float, float]:
    episode = run_episode(robot, reference_from_cmp(robot, cmp), ControllerConfig(), variant)
    assert not episode.diverged
    e = episode.e_task
    return float(np.linalg.norm(e[:, 0:3], axis=1).max()), float(np.linalg.norm(e[:, 6:9], axis=1).max())


def test_the_stiff_execution_tracks_and_the_cmp_reproduces_it(short_cmp) -> None:  # type: ignore[no-untyped-def]
    cmp, run = short_cmp
    assert np.abs(run.q - run.q_ref).max() < 1e-3  # stiff: below a milliradian with the load
    assert max(cmp.fit_rms["q_rad"]) < 1e-4
    assert max(cmp.fit_rms["tau_nm"]) < 0.05
    # the learned torque is the load: about 2.5 kg x 9.81 m/s^2 x lever on the shoulder joints
    assert 5.0 < np.abs(run.tau_f[:, 1]).max() < 30.0


def test_compliant_execution_with_tau_rec_tracks_and_without_it_sags(robot: Robot, short_cmp) -> None:  # type: ignore[no-untyped-def]
    cmp, _ = short_cmp
    rec_abs, rec_rel = tracking_max_m(robot, cmp, "rec")
    none_abs, none_rel = tracking_max_m(robot, cmp, "none")
    assert rec_abs < 3e-3 and rec_rel < 3e-3  # millimetres at K_q = 25 Nm/rad
    assert none_abs > 10.0 * rec_abs and none_abs > 0.05  # without the learned torque the load drags it down
    assert none_rel > 10.0 * rec_rel


@pytest.mark.slow
def test_load_or_learn_stores_then_loads_and_sets_aside_a_corrupt_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    robot, cmp, path = load_or_learn(2.5, folder=tmp_path)
    assert path.name == cmp_filename(2.5, False) and path.exists()
    _, again, _ = load_or_learn(2.5, folder=tmp_path)
    np.testing.assert_array_equal(again.weights_vector(), cmp.weights_vector())
    path.write_bytes(b"not a cmp")
    _, relearned, _ = load_or_learn(2.5, folder=tmp_path)
    assert (tmp_path / (path.name + ".stale")).read_bytes() == b"not a cmp"  # kept, not overwritten
    assert CMP.load(path, robot.model_hash).duration_s == relearned.duration_s


def test_an_unwritable_data_folder_is_a_clear_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(StorageError, match="not writable"):
        data_dir(blocker / "sub")


@pytest.mark.slow
def test_a_generalized_cmp_tracks_nearly_as_well_as_a_directly_learned_one() -> None:
    config = LearnConfig(task=TaskSpec(duration_s=6.0))
    cmps = [learn_cmp(Robot(RobotConfig(load_kg=m)), config)[0] for m in (0.5, 1.5, 3.0, 4.0)]
    gpr = CMPGeneralizer().fit(cmps)
    robot = Robot(RobotConfig(load_kg=2.2))
    direct, _ = learn_cmp(robot, config)
    predicted = gpr.predict(2.2)
    table_d, table_p = direct.tabulate(0.001), predicted.tabulate(0.001)
    peak = np.abs(table_d.tau_f).max()
    assert np.abs(table_p.tau_f - table_d.tau_f).max() < 0.03 * peak
    abs_d, rel_d = tracking_max_m(robot, direct, "rec")
    abs_p, rel_p = tracking_max_m(robot, predicted, "rec")
    assert abs_p < abs_d + 2e-3 and rel_p < rel_d + 2e-3  # within 2 mm of the directly learned CMP


def test_refused_files_are_moved_aside_under_numbered_names_never_overwritten(tmp_path, robot: Robot) -> None:  # type: ignore[no-untyped-def]
    from app.cmp.store import load_stored

    path = tmp_path / cmp_filename(2.5, False)
    for i in range(3):
        path.write_bytes(f"not an archive {i}".encode())
        assert load_stored(path, robot) is None
        assert not path.exists()
    kept = sorted(p.name for p in tmp_path.iterdir())
    assert kept == [path.name + ".stale", path.name + ".stale.1", path.name + ".stale.2"]
    assert (tmp_path / (path.name + ".stale")).read_bytes() == b"not an archive 0"
