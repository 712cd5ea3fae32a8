"""The orientation hold as its own term (tau_hold), the force translation's pause (Fig. 7), and the options
the experiment CLI and the sweep spec take for them: --orientation-hold and --expected-torque."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import app
from app.cli import build_parser
from app.cmp import CMP
from app.cmp.store import cmp_filename
from app.control import VARIANTS, Controller, ControllerConfig, Reference, variant_of
from app.control.config import VftPause
from app.errors import InputError, UnknownNameError
from app.learning import StiffRun
from app.robot import ARMS, Robot
from app.sweep.spec import SpecError, build_config, build_sensor, parse_spec

REPO = Path(app.__file__).resolve().parent.parent


def _state(robot: Robot, ref: Reference) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """A state off the reference (so every feedback term acts) with a torque the model does not expect."""
    k = len(ref.t_s) // 2
    q = ref.q_d[k] + np.linspace(-0.05, 0.05, robot.n_q)
    return float(ref.t_s[k]), q, np.full(robot.n_q, 0.05), np.full(robot.n_q, 1.0)


def _config(variant: str, hold: bool, translation: str = "aligned") -> ControllerConfig:
    return ControllerConfig(switches=VARIANTS[variant]._replace(tau_hold=hold), vft_translation=translation)  # type: ignore[arg-type]


def test_tau_hold_turns_the_hands_without_moving_the_tcps(robot: Robot, short_reference: Reference) -> None:
    t, q, qd, tau_m = _state(robot, short_reference)
    c = Controller(robot, short_reference, _config("entire", True))
    terms = c.step(t, q, qd, tau_m)
    n = robot.n_arm
    assert np.linalg.norm(terms.tau_hold) > 0.1  # the hands are turned off the target: the hold acts
    np.testing.assert_allclose(terms.tau_ff, terms.tau_rec + terms.tau_biman + terms.tau_vft + terms.tau_hold)
    # quasi-statically under one K_q for every joint, a torque tau displaces the TCP by J_p tau / K_q: the
    # hold's torque lies in the null space of each arm's position rows, so it moves neither TCP
    model, data = robot.pin_model, robot.pin_model.createData()
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    for i, arm in enumerate(ARMS):
        J = pin.getFrameJacobian(model, data, robot.tcp_frame_id[arm], pin.LOCAL_WORLD_ALIGNED)[:, i * n : (i + 1) * n]
        tau_i = terms.tau_hold[i * n : (i + 1) * n]
        assert np.linalg.norm(J[:3] @ tau_i) < 1e-9 * max(1.0, np.linalg.norm(tau_i))
        assert np.linalg.norm(J[3:] @ tau_i) > 1e-3  # but it turns the hand


def test_the_hold_is_switched_on_its_own(robot: Robot, short_reference: Reference) -> None:
    t, q, qd, tau_m = _state(robot, short_reference)
    off = Controller(robot, short_reference, _config("entire", False)).step(t, q, qd, tau_m)
    tau_vft_off, tau_hold_off = off.tau_vft.copy(), off.tau_hold.copy()
    on = Controller(robot, short_reference, _config("entire", True)).step(t, q, qd, tau_m)
    assert not np.any(tau_hold_off)  # off by default and when off
    np.testing.assert_allclose(on.tau_vft, tau_vft_off, atol=1e-12)  # the copy is the same either way
    # the hold acts without tau_vft too, and is zero for every variant by default
    alone = Controller(robot, short_reference, _config("biman", True)).step(t, q, qd, tau_m)
    assert not np.any(alone.tau_vft) and np.linalg.norm(alone.tau_hold) > 0.1
    for name, switches in VARIANTS.items():
        assert not switches.tau_hold, name


def test_with_variant_keeps_the_hold_and_the_variant_names_the_papers_terms() -> None:
    held = _config("entire", True)
    assert held.with_variant("biman").switches == VARIANTS["biman"]._replace(tau_hold=True)
    assert variant_of(held.switches) == "entire"
    assert variant_of(VARIANTS["vft"]) == "vft"
    assert not ControllerConfig().switches.tau_hold


def test_the_pause_leaves_out_one_arms_tau_vft_inside_its_window(robot: Robot, short_reference: Reference) -> None:
    t, q, qd, tau_m = _state(robot, short_reference)
    n = robot.n_arm
    paused = ControllerConfig(switches=VARIANTS["entire"], vft_pause=VftPause("right", t - 0.5, t + 0.5))
    inside = Controller(robot, short_reference, paused).step(t, q, qd, tau_m)
    assert not np.any(inside.tau_vft[n:]) and np.linalg.norm(inside.tau_vft[:n]) > 1e-3
    later = ControllerConfig(switches=VARIANTS["entire"], vft_pause=VftPause("right", t + 0.5, t + 1.0))
    outside = Controller(robot, short_reference, later).step(t, q, qd, tau_m)
    assert np.linalg.norm(outside.tau_vft[n:]) > 1e-3
    np.testing.assert_allclose(outside.tau_vft[:n], inside.tau_vft[:n])
    with pytest.raises(UnknownNameError):
        ControllerConfig(vft_pause=VftPause("middle", 0.0, 1.0))
    with pytest.raises(InputError):
        ControllerConfig(vft_pause=VftPause("left", 2.0, 1.0))


@pytest.mark.slow
def test_the_cli_takes_both_options_and_says_how_the_hold_is_switched() -> None:
    parser = build_parser()
    for command in ("experiment", "table"):
        sub = next(a for a in parser._subparsers._group_actions if a.dest == "command").choices[command]  # type: ignore[union-attr]
        text = " ".join(sub.format_help().split())
        assert "--orientation-hold" in text and "Off by default" in text and "tau_hold" in text, command
        assert "{posture,recorded}" in text and "rigid" in text, command
    args = parser.parse_args(
        ["experiment", "--variant", "entire", "--orientation-hold", "--expected-torque", "recorded"]
    )
    assert args.orientation_hold and args.expected_torque == "recorded"
    bad = subprocess.run(
        [sys.executable, "-m", "app", "experiment", "--variant", "entire", "--expected-torque", "guess"],
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(REPO), "PATH": ""},
        timeout=120,
    )
    assert bad.returncode == 2 and "posture" in bad.stderr


@pytest.mark.slow
def test_experiment_reports_the_options_it_ran(tmp_path: Path, short_cmp: tuple[CMP, StiffRun]) -> None:
    short_cmp[0].save(tmp_path / cmp_filename(2.5, False))
    common = ["--variant", "entire", "--push-start", "1", "--push-duration", "2", "--json", "--data", str(tmp_path)]

    def run(*flags: str) -> dict[str, object]:
        out = subprocess.run(
            [sys.executable, "-m", "app", "experiment", *common, *flags],
            capture_output=True,
            text=True,
            env={"PYTHONPATH": str(REPO), "PATH": ""},
            timeout=600,
            check=True,
        )
        return json.loads(out.stdout)  # type: ignore[no-any-return]

    plain = run()
    held = run("--orientation-hold", "--expected-torque", "recorded")
    assert (plain["orientation_hold"], plain["expected_torque"]) == (False, "posture")
    assert (held["orientation_hold"], held["expected_torque"]) == (True, "recorded")
    assert held["abs_rot_error_rad"] != plain["abs_rot_error_rad"]  # the hold turned the hands
    assert held["perturbation_n"] != plain["perturbation_n"]


def test_a_spec_sweeps_the_hold_the_expected_torque_the_sensor_and_the_rate() -> None:
    spec = parse_spec(
        {
            "grid": {
                "variant": ["biman", "entire"],
                "vft_translation": ["force", "aligned"],
                "orientation_hold": [False, True],
                "expected_torque": "all",
                "torque_noise": [0.0, 0.5],
                "rate_hz": [500],
            }
        },
        "s",
    )
    cases = spec.cases()
    # biman has no tau_vft: its translation does not act, so it runs once per hold, torque and noise
    assert len(cases) == (1 + 2) * 2 * 2 * 2
    assert {c.params["vft_translation"] for c in cases if c.params["variant"] == "biman"} == {"force"}
    held = next(c for c in cases if c.params["orientation_hold"] and c.params["expected_torque"] == "recorded")
    config = build_config(held.params)
    assert config.switches.tau_hold and config.expected_torque == "recorded"
    noisy = next(c for c in cases if c.params["torque_noise"] > 0)
    assert build_sensor(noisy.params).noise_std_nm == 0.5 and noisy.params["rate_hz"] == 500.0
    for grid, field in (({"rate_hz": [333]}, "rate_hz"), ({"orientation_hold": ["yes"]}, "orientation_hold")):
        with pytest.raises(SpecError, match=field):
            parse_spec({"grid": {"variant": "entire", **grid}}, "bad")


def test_a_draw_is_seeded_within_its_bounds_and_checked() -> None:
    draw = {
        "n": 40,
        "seed": 3,
        "push_arm": ["left", "right"],
        "push_dir": "sphere",
        "push_peak": {"uniform": [10, 60]},
        "push_start": {"uniform": [2, 15]},
        "rate_hz": {"choice": [1000, 500], "weights": [0, 1]},
    }
    spec = parse_spec({"grid": {"variant": ["biman", "entire"]}, "draw": draw}, "d")
    cases = spec.cases()
    assert len(cases) == 80 and len({c.case_id for c in cases}) == 80
    assert [c.case_id for c in cases] == [
        c.case_id for c in parse_spec({"grid": {"variant": ["biman", "entire"]}, "draw": draw}, "d").cases()
    ]
    other = parse_spec({"grid": {"variant": ["biman", "entire"]}, "draw": {**draw, "seed": 4}}, "d").cases()
    assert {c.case_id for c in other}.isdisjoint({c.case_id for c in cases})
    for c in cases:
        p = c.params
        assert 10.0 <= p["push_peak"] <= 60.0 and 2.0 <= p["push_start"] <= 15.0 and p["rate_hz"] == 500.0
        assert np.linalg.norm(p["push_dir"]) == pytest.approx(1.0, abs=1e-3)
    assert {c.params["push_arm"] for c in cases} == set(ARMS)
    # each push with every grid case: the same drawn pushes for biman and entire
    pushes = {v: sorted((c.params["push_peak"], c.params["push_start"]) for c in cases if c.params["variant"] == v)
              for v in ("biman", "entire")}  # fmt: skip
    assert pushes["biman"] == pushes["entire"]
    for bad, message in (
        ({"push_peak": {"uniform": [60, 10]}}, "low <= high"),
        ({"push_peak": {"uniform": [10, 900]}}, "push_peak"),
        ({"variant": ["rec"]}, "cannot be drawn"),
        ({"push_dir": "cube"}, "a rule is"),
    ):
        with pytest.raises(SpecError, match=message):
            parse_spec({"grid": {"variant": "entire"}, "draw": {"n": 5, **bad}}, "bad")
    with pytest.raises(SpecError, match="also in"):
        parse_spec({"grid": {"variant": "entire", "push_peak": [10]}, "draw": {"n": 5, "push_peak": [20]}}, "bad")


def test_the_api_takes_the_hold_and_the_expected_torque() -> None:
    from pydantic import ValidationError

    from app.server.api.schemas import SwitchesModel, SwitchesRequest

    assert SwitchesRequest(expected_torque="recorded").expected_torque == "recorded"
    assert SwitchesRequest(variant="entire", tau_hold=True).tau_hold  # a variant with the hold
    assert SwitchesRequest(tau_hold=False).tau_hold is False  # the hold alone
    for bad in ({"expected_torque": "guess"}, {"variant": "entire", "tau_rec": True}, {"tau_hold": "yes"}):
        with pytest.raises(ValidationError):
            SwitchesRequest(**bad)
    assert SwitchesModel(**VARIANTS["entire"]._asdict()).tau_hold is False


def test_a_live_session_switches_the_hold_and_the_expected_torque(
    robot: Robot, short_cmp: tuple[CMP, StiffRun], short_reference: Reference, tmp_path: Path
) -> None:
    from app.server.protocol import SetExpectedTorque, SetSwitches
    from app.server.runlog import RunStore
    from app.server.session import LiveSession

    session = LiveSession(robot, short_cmp[0], RunStore(tmp_path / "runs"), reference=short_reference)
    session.submit(SetSwitches(VARIANTS["entire"]._replace(tau_hold=True)))
    session.submit(SetExpectedTorque("recorded"))
    for _ in range(5):
        session.tick()
    snap = session.snapshot()
    assert snap.switches.tau_hold and snap.expected_torque == "recorded"
    assert session.controller.config.expected_torque == "recorded" and session.controller.config.switches.tau_hold
    session.submit(SetExpectedTorque("guess"))  # type: ignore[arg-type]
    for _ in range(3):
        session.tick()  # refused, and the loop goes on
    assert session.snapshot().expected_torque == "recorded"


def test_a_generalized_cmp_says_its_standard_deviation_is_not_calibrated(robot: Robot) -> None:
    from app.family import LoadCMP, describe_generalized

    text = describe_generalized(2.2, LoadCMP(None, True, (1.5, 3.0), 0.13, None))  # type: ignore[arg-type]
    assert "not calibrated" in text and "python -m app learn --load 2.2" in text
