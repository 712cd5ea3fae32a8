"""The command line (contracts in DESIGN.md): learn, experiment, table, bench, serve."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from app.control import ControllerConfig

from app.control.config import GAIN_LIMITS, VARIANTS, VFT_TRANSLATIONS
from app.errors import BimanualCmpError
from app.robot import DEFAULT_LOAD_KG, MAX_LOAD_KG
from app.sim import PushProfile
from app.trajectory import TaskSpec

#: The defaults of a scripted push (the paper's experiment).
PUSH = PushProfile()


def finite_float(text: str) -> float:
    """argparse type: a finite float (NaN and inf are refused with a message)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def nonnegative_float(text: str) -> float:
    value = finite_float(text)
    if value < 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def direction(text: str) -> tuple[float, float, float]:
    """argparse type: 'X,Y,Z', three finite numbers not all zero."""
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"{text!r} must be three comma-separated numbers, e.g. 0,1,0")
    x, y, z = (finite_float(p.strip()) for p in parts)
    if x == y == z == 0.0:
        raise argparse.ArgumentTypeError("the push direction must not be zero")
    return (x, y, z)


def port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{value} is not a port in 1-65535")
    return value


def load_kg(text: str) -> float:
    value = nonnegative_float(text)
    if value > MAX_LOAD_KG:
        raise argparse.ArgumentTypeError(f"{text!r} is beyond {MAX_LOAD_KG:g} kg")
    return value


def add_push_arguments(p: argparse.ArgumentParser) -> None:
    d = PUSH.direction
    p.add_argument("--push-arm", choices=("left", "right"), default=PUSH.arm, help=f"arm to push (default {PUSH.arm})")
    p.add_argument(
        "--push-dir",
        type=direction,
        default=d,
        help=f"world direction X,Y,Z (default {d[0]:g},{d[1]:g},{d[2]:g}); write a negative one as --push-dir=-1,0,0",
    )
    p.add_argument(
        "--push-peak",
        type=nonnegative_float,
        default=PUSH.peak_n,
        help=f"peak force [N]; 0: no push (default {PUSH.peak_n:g})",
    )
    p.add_argument(
        "--push-start",
        type=nonnegative_float,
        default=PUSH.start_s,
        help=f"start of the push [s] (default {PUSH.start_s:g})",
    )
    p.add_argument(
        "--push-duration",
        type=positive_float,
        default=PUSH.duration_s,
        help=f"length of the push [s] (default {PUSH.duration_s:g})",
    )
    p.add_argument(
        "--load", type=load_kg, default=DEFAULT_LOAD_KG, help=f"load per arm [kg] (default {DEFAULT_LOAD_KG:g})"
    )
    p.add_argument("--data", default=None, help="data folder (default $BIMANUAL_CMP_DATA or ./data)")
    p.add_argument("--redundant", action="store_true", help="7-joint arms with the null-space posture task")
    p.add_argument(
        "--vft-translation",
        choices=VFT_TRANSLATIONS,
        default=None,
        help="what tau_vft copies onto the other arm: the estimated force (the paper) or the TCP displacement",
    )
    p.add_argument("--k-rel-rot", type=nonnegative_float, default=None, help="relative orientation gain [Nm/rad]")


def controller_config_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> ControllerConfig:
    """The controller configuration the flags ask for (defaults where they are silent)."""
    from dataclasses import replace

    from app.control import ControllerConfig

    config = ControllerConfig()
    if args.vft_translation is not None:
        config = replace(config, vft_translation=args.vft_translation)
    if args.k_rel_rot is not None:
        top = min(GAIN_LIMITS["K_rel_rot_nm_per_rad"].high, GAIN_LIMITS["D_rel_rot_nms_per_rad"].high / 0.04)
        if args.k_rel_rot > top:
            parser.error(f"--k-rel-rot must be at most {top:g} Nm/rad")
        # critical-ish damping for the wrist's inertia, scaled with the stiffness
        gains = config.gains.updated(K_rel_rot_nm_per_rad=args.k_rel_rot, D_rel_rot_nms_per_rad=0.04 * args.k_rel_rot)
        config = replace(config, gains=gains)
    return config


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m app", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("learn", help="learn the CMPs into the data folder")
    p.add_argument(
        "--load", type=load_kg, nargs="+", default=[DEFAULT_LOAD_KG], help=f"loads [kg] (default {DEFAULT_LOAD_KG:g})"
    )
    p.add_argument("--out", default=None, help="data folder (default $BIMANUAL_CMP_DATA or ./data)")
    p.add_argument("--redundant", action="store_true", help="7-joint arms (joint 3 unlocked)")

    p = sub.add_parser("experiment", help="one scripted experiment")
    p.add_argument("--variant", choices=tuple(VARIANTS), required=True)
    add_push_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("table", help="reproduce Table I and the paper's figures")
    p.add_argument("--out", default="out", help="output folder (default ./out)")
    p.add_argument("--grid", action="store_true", help="also compare the two force translations on a grid of pushes")
    add_push_arguments(p)

    p = sub.add_parser("bench", help="timings: bare mj_step, control tick, real-time factor")
    p.add_argument("--json", action="store_true")
    p.add_argument("--ticks", type=int, default=5000, help="ticks to time (default 5000)")
    p.add_argument("--server", action="store_true", help="load-test a live server instead (loopback only)")
    p.add_argument("--clients", type=int, default=4, help="with --server: scene clients (default 4)")
    p.add_argument("--rate", type=positive_float, default=50.0, help="with --server: API requests/s (default 50)")
    p.add_argument("--seconds", type=positive_float, default=20.0, help="with --server: duration (default 20)")

    p = sub.add_parser("serve", help="the live demo")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=port, default=8000)
    p.add_argument("--viser-port", type=port, default=8080)
    p.add_argument("--data", default=None)
    p.add_argument("--redundant", action="store_true", help="7-joint arms (joint 3 unlocked)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command](args, parser)
    except BimanualCmpError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ValueError | KeyError) else 1


def print_result(result: dict[str, object], as_json: bool) -> None:
    """One JSON object on one line, or aligned ``key: value`` lines for people."""
    if as_json:
        print(json.dumps(result))
        return
    width = max(len(k) for k in result)
    for key, value in result.items():
        print(f"{key:>{width}}: {value:.4g}" if isinstance(value, float) else f"{key:>{width}}: {value}")


def push_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> PushProfile | None:
    """The scripted push the flags ask for (None for --push-peak 0), checked before anything is learned."""
    if args.push_peak == 0.0:
        return None
    task_s = TaskSpec().duration_s  # the task every CMP is learned for
    if args.push_start > task_s:
        parser.error(f"--push-start {args.push_start:g} is after the end of the task ({task_s:g} s)")
    try:
        return PushProfile(args.push_arm, args.push_dir, args.push_peak, args.push_start, args.push_duration)
    except BimanualCmpError as exc:
        parser.error(str(exc))


def cmd_learn(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from tqdm import tqdm

    from app.learning import load_or_learn

    for load in args.load:
        with tqdm(total=100, desc=f"learning CMP for {load:.2f} kg", unit="%") as bar:

            def progress(k: int, n: int, bar: tqdm = bar) -> None:
                bar.n = int(100 * k / max(n, 1))
                bar.refresh()

            _, cmp, path = load_or_learn(load, args.redundant, args.out, progress, relearn=True)
            bar.n = 100
            bar.refresh()
        rms_q = max(cmp.fit_rms["q_rad"])
        rms_tau = max(cmp.fit_rms["tau_nm"])
        print(f"saved {path} (fit RMS: q {rms_q:.2e} rad, tau {rms_tau:.2e} Nm)")
    return 0


def cmd_experiment(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from app.experiment import run_experiment
    from app.learning import load_or_learn

    push = push_from_args(args, parser)
    config = controller_config_from_args(args, parser)
    robot, cmp, _ = load_or_learn(args.load, args.redundant, folder=args.data)
    result, _, _ = run_experiment(robot, cmp, args.variant, push, config)
    result.update(load_kg=args.load, redundant=args.redundant, vft_translation=config.vft_translation)
    print_result(result, args.json)
    return 0


def cmd_table(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from app.report import write_table

    push = push_from_args(args, parser)
    if push is None:
        parser.error("the table needs a push: --push-peak must be > 0")
    config = controller_config_from_args(args, parser)
    from pathlib import Path

    from app.cmp.store import writable_folder
    from app.errors import StorageError

    try:
        writable_folder(Path(args.out), "output folder")
    except StorageError as exc:
        parser.error(f"--out {args.out}: {exc}")
    paths = write_table(args.out, push, args.load, args.data, config, args.redundant)
    if args.grid:
        from app.grid import run_grid

        paths += run_grid(args.out, args.load, args.data)
    for p in paths:
        print(p)
    return 0


def cmd_bench(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from app.bench import run_bench

    if args.server:
        from app.loadtest import MAX_CLIENTS, MAX_RATE_HZ, MAX_SECONDS, run_server_bench

        if not 1 <= args.clients <= MAX_CLIENTS:
            parser.error(f"--clients must be in [1, {MAX_CLIENTS}]")
        if args.rate > MAX_RATE_HZ or not 5.0 <= args.seconds <= MAX_SECONDS:
            parser.error(f"--rate must be at most {MAX_RATE_HZ:g} and --seconds in [5, {MAX_SECONDS:g}]")
        print_result(run_server_bench(args.clients, args.rate, args.seconds), args.json)
        return 0
    if not 100 <= args.ticks <= 1_000_000:
        parser.error("--ticks must be in [100, 1000000]")
    print_result(run_bench(args.ticks), args.json)
    return 0


def cmd_serve(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from app.server.app import serve

    if args.port == args.viser_port:
        parser.error("--port and --viser-port must differ")
    return serve(args.host, args.port, args.viser_port, args.data, args.redundant)


COMMANDS = {
    "learn": cmd_learn,
    "experiment": cmd_experiment,
    "table": cmd_table,
    "bench": cmd_bench,
    "serve": cmd_serve,
}
