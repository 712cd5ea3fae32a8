"""The command line: learn, experiment, table, bench, serve, sweep (the flags and keys other code relies on are
listed in the README's "What the commands do")."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from app.control import ControllerConfig
    from app.server.compare import RigSpec

from app.control.config import EXPECTED_TORQUES, GAIN_LIMITS, VARIANTS, VFT_TRANSLATIONS
from app.errors import BimanualCmpError
from app.robot import DEFAULT_LOAD_KG, MAX_LOAD_KG, physics_dt_s
from app.sim import PushProfile, SensorConfig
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


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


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


def load_list(text: str) -> list[float]:
    """argparse type: comma-separated loads [kg], e.g. 0.5,1.5,3,4 (each as --load takes it), at least two."""
    loads = [load_kg(part.strip()) for part in text.split(",")]
    if len(set(loads)) < 2:
        raise argparse.ArgumentTypeError(f"{text!r}: a family needs at least two different loads")
    return loads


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
        help="what tau_vft copies onto the other arm: the estimated force (the paper), the TCP displacement, "
        "or the displacement of a pure TCP force with the hands' orientations held (aligned)",
    )
    p.add_argument(
        "--orientation-hold",
        action="store_true",
        help="add tau_hold, the hands' orientation hold (not in the paper): it turns the hands towards the absolute "
        "target and towards each other without moving them. Off by default; this flag switches it on (the API: "
        'POST /api/switches {"tau_hold": true}; the scene panel: the tau_hold box; a sweep spec: orientation_hold)',
    )
    p.add_argument(
        "--expected-torque",
        choices=EXPECTED_TORQUES,
        default=None,
        help="the expected joint torque the perturbation is estimated against: 'posture' (default) takes the load "
        "as a rigid weight and re-expresses the learned load torque at the actual posture; 'recorded' is the "
        "paper's literal f_dyn + tau_rec, the load torque as recorded at the desired posture",
    )
    p.add_argument("--k-rel-rot", type=nonnegative_float, default=None, help="relative orientation gain [Nm/rad]")
    p.add_argument(
        "--torque-noise",
        type=nonnegative_float,
        default=0.0,
        help="torque sensor noise, std per joint [Nm] (default 0)",
    )
    p.add_argument(
        "--torque-bias", type=finite_float, default=0.0, help="torque sensor bias, per joint [Nm] (default 0)"
    )
    p.add_argument(
        "--rate-hz",
        type=positive_float,
        default=None,
        help="control rate [Hz]: 1000 divided by a whole number, e.g. 500 (the paper's); default every physics tick",
    )


def realism_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> tuple[SensorConfig, float | None]:
    """The torque sensors and the control rate the flags ask for, checked before anything runs."""
    from app.errors import InputError
    from app.experiment import control_decimation

    try:
        sensor = SensorConfig(noise_std_nm=args.torque_noise, bias_nm=args.torque_bias)
        if args.rate_hz is not None:
            control_decimation(args.rate_hz, physics_dt_s())
    except InputError as exc:
        parser.error(str(exc))
    return sensor, args.rate_hz


def controller_config_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> ControllerConfig:
    """The controller configuration the flags ask for (defaults where they are silent)."""
    from dataclasses import replace

    from app.control import ControllerConfig

    config = ControllerConfig()
    if args.vft_translation is not None:
        config = replace(config, vft_translation=args.vft_translation)
    if args.expected_torque is not None:
        config = replace(config, expected_torque=args.expected_torque)
    if args.orientation_hold:
        config = replace(config, switches=config.switches._replace(tau_hold=True))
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
    p.add_argument(
        "--loads",
        type=load_list,
        default=None,
        help="a family of loads, e.g. 0.5,1.5,3,4 [kg]: other loads in their range are then generalized by GPR",
    )
    p.add_argument("--out", default=None, help="data folder (default $BIMANUAL_CMP_DATA or ./data)")
    p.add_argument("--redundant", action="store_true", help="7-joint arms (joint 3 unlocked)")

    p = sub.add_parser("experiment", help="one scripted experiment")
    p.add_argument("--variant", choices=tuple(VARIANTS), required=True)
    add_push_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("table", help="reproduce Table I and the paper's figures")
    p.add_argument("--out", default="out", help="output folder (default ./out)")
    p.add_argument(
        "--grid",
        nargs="?",
        const="builtin:table_grid",
        default=None,
        metavar="SPEC",
        help="also run the claims push by push on the sweep engine: the tuning set builtin:table_grid (default), "
        "or builtin:report_set (the pushes nothing was tuned on, which the README quotes), or any sweep spec",
    )
    p.add_argument(
        "--workers", type=positive_int, default=None, help="with --grid: worker processes (default: one per core)"
    )
    add_push_arguments(p)

    p = sub.add_parser("bench", help="timings: bare mj_step, control tick, real-time factor")
    p.add_argument("--json", action="store_true")
    p.add_argument("--ticks", type=int, default=5000, help="ticks to time (default 5000)")
    p.add_argument("--server", action="store_true", help="load-test a live server instead (loopback only)")
    p.add_argument("--sweep", action="store_true", help="time the sweep engines instead: cases/s on 1 and 2 workers")
    p.add_argument("--cases", type=positive_int, default=64, help="with --sweep: cases timed per run (default 64)")
    p.add_argument("--clients", type=int, default=4, help="with --server: scene clients (default 4)")
    p.add_argument("--rate", type=positive_float, default=50.0, help="with --server: API requests/s (default 50)")
    p.add_argument(
        "--seconds", type=positive_float, default=None, help="with --server: duration (default 20; 60 with --abuse)"
    )
    p.add_argument(
        "--browsers", type=int, default=0, help="with --server: headless Chromium pages showing the scene (default 0)"
    )
    p.add_argument(
        "--abuse",
        action="store_true",
        help="with --server: 24 scene clients dragging both arms hard, a 200 N push, 4 exporting clients "
        "and the API stream (--rate, --seconds; default 60 s)",
    )
    p.add_argument(
        "--compare",
        type=positive_int,
        default=1,
        metavar="N",
        help="with --server: N rigs in the loop (serve --compare entire,biman,rec,vft,none, the first N; default 1)",
    )

    from app.sweep.engines import ENGINES

    p = sub.add_parser("sweep", help="a grid of experiments from a TOML spec, on a process pool or Dask; resumable")
    p.add_argument("spec", help="the spec (TOML; see README), or builtin:NAME, e.g. builtin:table_grid")
    p.add_argument("--out", required=True, help="results folder; run again into it to resume")
    p.add_argument("--engine", choices=ENGINES, default="local", help="local process pool (default) or Dask")
    p.add_argument("--workers", type=positive_int, default=None, help="worker processes (default: one per core)")
    p.add_argument("--scheduler", default=None, help="with --engine dask: an existing scheduler, tcp://host:8786")
    p.add_argument("--data", default=None, help="data folder (default $BIMANUAL_CMP_DATA or ./data)")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    add_serve_parser(sub)
    return parser


# -- serve -----------------------------------------------------------------------------------------
def bind_host(text: str) -> str:
    """argparse type: an address to bind (a name or an IP literal, no port or scheme)."""
    if not text or any(c in text for c in "/ @?#") or len(text) > 253:
        raise argparse.ArgumentTypeError(f"{text!r} is not a host name or address")
    return text


def allowed_host(text: str) -> str:
    """argparse type: a host name the Host header may carry."""
    name = bind_host(text).lower()
    if name in ("*", "0.0.0.0", "::"):
        raise argparse.ArgumentTypeError(f"{text!r}: name each host; wildcards are not allowed")
    return name


def token_text(text: str) -> str:
    """argparse type: a token of at least 8 printable characters without spaces."""
    if len(text) < 8 or not text.isprintable() or any(c.isspace() for c in text) or ";" in text:
        raise argparse.ArgumentTypeError("the token must be at least 8 printable characters without spaces or ';'")
    return text


def compare_list(text: str) -> tuple[RigSpec, ...]:
    """argparse type: a --compare list of variants (app.server.compare.parse_compare)."""
    from app.server.compare import parse_compare

    try:
        return parse_compare(text)
    except BimanualCmpError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_serve_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from app.server.runlog import MIB, RunLimits
    from app.server.security import DEFAULT_MAX_SCENE_CLIENTS, TOKEN_ENV

    d = RunLimits()
    p = sub.add_parser(
        "serve",
        help="the live demo",
        description="The live demo: landing page, API and 3D scene (under /scene), all on --port.",
    )
    p.add_argument("--host", type=bind_host, default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=port, default=8000, help="the one port a browser uses (default 8000)")
    p.add_argument(
        "--viser-port", type=port, default=8080, help="internal port of the scene server, on 127.0.0.1 (default 8080)"
    )
    p.add_argument("--data", default=None, help="data folder (default $BIMANUAL_CMP_DATA or ./data)")
    p.add_argument(
        "--max-scene-clients",
        type=positive_int,
        default=DEFAULT_MAX_SCENE_CLIENTS,
        help=f"scene websockets at once; more are refused until one closes (default {DEFAULT_MAX_SCENE_CLIENTS})",
    )
    p.add_argument("--redundant", action="store_true", help="7-joint arms (joint 3 unlocked)")
    p.add_argument(
        "--load",
        type=load_kg,
        default=DEFAULT_LOAD_KG,
        help=f"load per arm [kg] (default {DEFAULT_LOAD_KG:g}); generalized by GPR if not learned (learn --loads)",
    )
    p.add_argument(
        "--token",
        type=token_text,
        default=None,
        help=f"token every request needs (default ${TOKEN_ENV}; generated when --host is not loopback)",
    )
    p.add_argument(
        "--allow-host",
        type=allowed_host,
        action="append",
        default=[],
        metavar="NAME",
        help="a further name the Host header may carry (repeatable)",
    )
    p.add_argument(
        "--run-max-mb", type=positive_float, default=d.max_bytes / MIB, help="a recording ends at this size [MiB]"
    )
    p.add_argument(
        "--run-max-s", type=positive_float, default=d.max_duration_s, help="a recording ends after this long [s]"
    )
    p.add_argument(
        "--run-min-free-mb",
        type=nonnegative_float,
        default=d.min_free_bytes / MIB,
        help="a recording needs this much free space to start [MiB]",
    )
    p.add_argument(
        "--compare",
        type=compare_list,
        default=(),
        metavar="V1,V2,...",
        help="compare mode: one rig per variant (e.g. rec,biman,entire), stepped in lockstep under the same push; "
        "the first is the main rig",
    )
    p.add_argument(
        "--no-shadows",
        dest="shadows",
        action="store_false",
        help="lights without shadows: a browser with no GPU (software WebGL) draws the scene about 3x faster",
    )
    p.add_argument("--runs-keep", type=positive_int, default=d.keep_runs, help="keep at most this many runs")
    p.add_argument(
        "--runs-keep-mb", type=positive_float, default=d.keep_bytes / MIB, help="keep at most this much of runs [MiB]"
    )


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


def check_output_folder(out: str, parser: argparse.ArgumentParser) -> None:
    """--out must be a folder this user can write (created if missing); exit 2 with a message if not."""
    from pathlib import Path

    from app.cmp.store import writable_folder
    from app.errors import StorageError

    try:
        writable_folder(Path(out), "output folder")
    except StorageError as exc:
        parser.error(f"--out {out}: {exc}")


def cmd_learn(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from tqdm import tqdm

    from app.learning import load_or_learn

    for load in args.loads or args.load:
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
    from app.family import cmp_for_load, describe_generalized

    push = push_from_args(args, parser)
    config = controller_config_from_args(args, parser)
    sensor, rate_hz = realism_from_args(args, parser)
    robot, chosen = cmp_for_load(args.load, args.redundant, args.data)
    if chosen.generalized:
        print(describe_generalized(args.load, chosen), file=sys.stderr)
    result, _, _ = run_experiment(robot, chosen.cmp, args.variant, push, config, sensor=sensor, rate_hz=rate_hz)
    result.update(
        cmp_source="generalized" if chosen.generalized else "learned",
        gpr_training_loads_kg=list(chosen.training_loads_kg) if chosen.generalized else None,
        gpr_torque_std_nm=chosen.torque_std_nm,
    )
    result.update(
        load_kg=args.load,
        redundant=args.redundant,
        vft_translation=config.vft_translation,
        orientation_hold=bool(config.switches.tau_hold),
        expected_torque=config.expected_torque,
        torque_noise_nm=sensor.noise_std_nm,
        torque_bias_nm=sensor.bias_nm,
        rate_hz=rate_hz if rate_hz is not None else 1.0 / physics_dt_s(),
    )
    print_result(result, args.json)
    return 0


def cmd_table(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from app.report import write_table

    push = push_from_args(args, parser)
    if push is None:
        parser.error("the table needs a push: --push-peak must be > 0")
    config = controller_config_from_args(args, parser)
    check_output_folder(args.out, parser)
    if args.grid is not None:
        from app.sweep.spec import load_spec

        load_spec(args.grid)  # a bad spec exits 2 before anything runs
    sensor, rate_hz = realism_from_args(args, parser)
    paths = write_table(args.out, push, args.load, args.data, config, args.redundant, sensor, rate_hz)
    if args.grid is not None:
        from app.grid import run_grid

        grid_paths = run_grid(args.out, args.grid, args.data, args.workers)
        print(grid_paths[0].read_text())  # grid.md: the tallies the README quotes
        paths += grid_paths
    for p in paths:
        print(p)
    return 0


def cmd_bench(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from app.bench.tick import run_bench

    if args.sweep:
        from app.sweep.bench import run_sweep_bench

        print_result(run_sweep_bench(args.cases), args.json)
        return 0
    if args.server:
        from app.bench.server import MAX_BROWSERS, MAX_CLIENTS, MAX_RATE_HZ, MAX_SECONDS, run_server_bench

        if not 1 <= args.clients <= MAX_CLIENTS:
            parser.error(f"--clients must be in [1, {MAX_CLIENTS}]")
        seconds = args.seconds if args.seconds is not None else (60.0 if args.abuse else 20.0)
        if args.rate > MAX_RATE_HZ or not 5.0 <= seconds <= MAX_SECONDS:
            parser.error(f"--rate must be at most {MAX_RATE_HZ:g} and --seconds in [5, {MAX_SECONDS:g}]")
        if not 0 <= args.browsers <= MAX_BROWSERS:
            parser.error(f"--browsers must be in [0, {MAX_BROWSERS}]")
        from app.server.compare import MAX_RIGS

        if args.compare > MAX_RIGS:
            parser.error(f"--compare must be in [1, {MAX_RIGS}]")
        result = run_server_bench(
            args.clients, args.rate, seconds, browsers=args.browsers, abuse=args.abuse, compare=args.compare
        )
        print_result(result, args.json)
        return 0
    if args.abuse:
        parser.error("--abuse needs --server")
    if not 100 <= args.ticks <= 1_000_000:
        parser.error("--ticks must be in [100, 1000000]")
    print_result(run_bench(args.ticks), args.json)
    return 0


def cmd_serve(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from app.server.app import ServeOptions, serve
    from app.server.runlog import MIB, RunLimits

    if args.port == args.viser_port:
        parser.error("--port and --viser-port must differ")
    limits = RunLimits(
        max_bytes=int(args.run_max_mb * MIB),
        max_duration_s=args.run_max_s,
        min_free_bytes=int(args.run_min_free_mb * MIB),
        keep_runs=args.runs_keep,
        keep_bytes=int(args.runs_keep_mb * MIB),
    )
    options = ServeOptions(
        host=args.host,
        port=args.port,
        viser_port=args.viser_port,
        data=args.data,
        redundant=args.redundant,
        token=args.token,
        allow_hosts=tuple(args.allow_host),
        limits=limits,
        load_kg=args.load,
        max_scene_clients=args.max_scene_clients,
        compare=args.compare,
        shadows=args.shadows,
    )
    return serve(options)


def cmd_sweep(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from app.sweep.run import run_sweep
    from app.sweep.spec import load_spec

    if args.scheduler is not None and args.engine != "dask":
        parser.error("--scheduler needs --engine dask")
    if args.scheduler is not None and args.workers is not None:
        parser.error("--workers sizes a LocalCluster; the cluster at --scheduler has its own workers")
    spec = load_spec(args.spec)
    check_output_folder(args.out, parser)
    try:
        result = run_sweep(spec, args.out, args.engine, args.workers, args.scheduler, args.data)
    except KeyboardInterrupt:
        print(f"interrupted: the finished cases are kept in {args.out}; run again to resume", file=sys.stderr)
        return 130
    print_result(result, args.json)
    return 0


COMMANDS = {
    "learn": cmd_learn,
    "experiment": cmd_experiment,
    "table": cmd_table,
    "bench": cmd_bench,
    "serve": cmd_serve,
    "sweep": cmd_sweep,
}
