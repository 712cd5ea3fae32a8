"""The paper's claims, for pushes on either arm in several directions (not only the tuned one)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from app.control import ControllerConfig
from app.errors import InputError
from app.experiment import metrics, run_episode
from app.robot import Robot
from app.sim import PushProfile

DURATION_S = 6.0
PUSHES = [
    PushProfile("left", (0.0, 1.0, 0.0), 20.0, 2.5, 3.0),
    PushProfile("right", (0.0, 0.0, -1.0), 20.0, 2.5, 3.0),
    PushProfile("right", (1.0, -1.0, 1.0), 20.0, 2.5, 3.0),
    PushProfile("left", (-1.0, 0.0, 0.3), 20.0, 2.5, 3.0),
]
VARIANTS = ("rec", "biman", "vft", "entire")


@pytest.fixture(scope="module")
def free_runs(robot: Robot, short_reference):  # type: ignore[no-untyped-def]
    return {
        v: run_episode(robot, short_reference, ControllerConfig(), v, None, duration_s=DURATION_S) for v in VARIANTS
    }


@pytest.mark.parametrize("push", PUSHES, ids=lambda p: f"{p.arm}{p.direction}")
def test_table_one_claims_hold_for_this_push(robot: Robot, short_reference, free_runs, push: PushProfile) -> None:  # type: ignore[no-untyped-def]
    m = {}
    for v in VARIANTS:
        episode = run_episode(robot, short_reference, ControllerConfig(), v, push, duration_s=DURATION_S)
        assert not episode.diverged, v
        m[v] = metrics(episode, free_runs[v], push)
    rec = m["rec"]
    # the symmetric controller keeps the relative task under the push ...
    assert m["biman"]["rel_error_m"] <= 0.2 * rec["rel_error_m"]
    assert m["entire"]["rel_error_m"] <= 0.2 * rec["rel_error_m"]
    # ... while the force translation keeps the pair compliant in the absolute task
    assert m["entire"]["abs_error_m"] >= 1.5 * m["biman"]["abs_error_m"]
    assert m["vft"]["abs_error_m"] >= 1.5 * m["biman"]["abs_error_m"]
    # with vft the other arm follows the push, the same way
    assert m["vft"]["other_arm_along_push_m"] > 0.3 * m["vft"]["pushed_arm_along_push_m"] > 0.0
    assert abs(m["rec"]["other_arm_along_push_m"]) < 1e-3  # without it the other arm stays put
    # the estimate from joint torques recovers the true push within 10 % at its peak
    for v in VARIANTS:
        assert m[v]["applied_n"] == pytest.approx(push.peak_n, rel=1e-3)
        assert abs(m[v]["perturbation_n"] - m[v]["applied_n"]) <= 0.1 * m[v]["applied_n"], v


def test_unperturbed_rec_tracks_in_millimetres(free_runs) -> None:  # type: ignore[no-untyped-def]
    e = free_runs["rec"].e_task
    assert np.linalg.norm(e[:, 0:3], axis=1).max() < 3e-3
    assert np.linalg.norm(e[:, 6:9], axis=1).max() < 3e-3


def test_push_profile_validation() -> None:
    with pytest.raises(InputError, match="direction"):
        PushProfile(direction=(0.0, 0.0, 0.0))
    with pytest.raises(InputError, match="duration"):
        PushProfile(duration_s=-1.0)
    with pytest.raises(InputError, match="peak"):
        PushProfile(peak_n=float("nan"))
    bump = PushProfile(peak_n=10.0, start_s=1.0, duration_s=2.0)
    assert bump.magnitude_n(2.0) == pytest.approx(10.0) and bump.magnitude_n(0.5) == 0.0


@pytest.mark.parametrize(
    "args",
    [
        ["--variant", "everything"],
        ["--variant", "rec", "--push-dir", "1,2"],
        ["--variant", "rec", "--push-dir", "a,b,c"],
        ["--variant", "rec", "--push-duration", "-1"],
        ["--variant", "rec", "--push-peak", "nan"],
        ["--variant", "rec", "--push-arm", "middle"],
        ["--variant", "rec", "--load", "inf"],
    ],
)
@pytest.mark.slow
def test_bad_experiment_flags_exit_2_with_a_message(args: list[str]) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "app", "experiment", *args], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert "error" in proc.stderr


@pytest.mark.slow
def test_experiment_cli_prints_the_contract_keys(tmp_path) -> None:  # type: ignore[no-untyped-def]
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "app",
            "experiment",
            "--variant",
            "entire",
            "--push-peak",
            "0",
            "--json",
            "--data",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in (
        "variant",
        "abs_error_m",
        "rel_error_m",
        "perturbation_n",
        "applied_n",
        "tracking_abs_max_m",
        "tracking_rel_max_m",
        "sim_s",
        "wall_s",
    ):
        assert key in out, key
    assert out["variant"] == "entire" and out["applied_n"] == 0.0
    assert out["tracking_abs_max_m"] < 3e-3 and out["sim_s"] > 0
