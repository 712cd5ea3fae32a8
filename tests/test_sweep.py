"""``python -m app sweep``: specs, both engines giving the same rows, resuming a killed sweep."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import app
from app.cli import main
from app.cmp import CMP
from app.control import ControllerConfig, Gains, Reference
from app.errors import StorageError
from app.experiment import metrics, run_episode
from app.learning import StiffRun
from app.robot import Robot
from app.sim import PushProfile
from app.sweep._core import cmp_filename
from app.sweep.runner import TIMING_COLUMNS, CaseRunner
from app.sweep.spec import SpecError, builtin_specs, load_spec, parse_spec
from app.sweep.store import JOURNAL_NAME, ResultStore, read_results
from app.sweep.summary import pareto_front, write_summary

REPO = Path(app.__file__).resolve().parent.parent
# 16 cases of 1.7 s episodes: both engines run them in seconds
SMALL_SPEC = """
[grid]
variant = ["vft", "entire"]
push_arm = "all"
push_peak = [0, 15]
K_rel_pos_n_per_m = [1000, 2000]
push_start = 0.5
push_duration = 1.0

[run]
tail_s = 0.2
"""
# 24 cases of 2 s episodes on one worker: long enough to be killed halfway
RESUME_SPEC = """
[grid]
variant = ["biman", "entire"]
push_dir = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 1, -1]]
push_peak = [5, 10, 20]
push_start = 0.5
push_duration = 1.0

[run]
tail_s = 0.5
"""
CONTRACT_KEYS = {"cases", "done", "failed", "wall_s", "results", "engine", "workers"}


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory, short_cmp: tuple[CMP, StiffRun]) -> Path:
    """A data folder holding the short (8 s) task's CMP for the default load, as load_or_learn stores it."""
    folder = tmp_path_factory.mktemp("data")
    short_cmp[0].save(folder / cmp_filename(2.5, False))
    return folder


def write_spec(folder: Path, text: str, name: str = "spec.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


def sweep(spec: Path, out: Path, data: Path, *flags: str) -> subprocess.Popen[str]:
    """``python -m app sweep`` in a process (and session) of its own, to be killed."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    command = [sys.executable, "-m", "app", "sweep", str(spec), "--out", str(out), "--data", str(data), *flags]
    return subprocess.Popen(
        command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )


def sweep_json(capsys: pytest.CaptureFixture[str], spec: Path, out: Path, data: Path, *flags: str) -> dict[str, Any]:
    """``python -m app sweep ... --json`` in this process (its workers are processes of their own)."""
    code = main(["sweep", str(spec), "--out", str(out), "--data", str(data), "--json", *flags])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    result: dict[str, Any] = json.loads(captured.out)  # stdout holds the one JSON object ...
    assert ("sweep:" in captured.err) == (result["ran"] > 0)  # ... and the progress bar is on stderr, if any ran
    return result


def same_value(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=0.0, abs_tol=1e-9) or (math.isnan(a) and math.isnan(b))
    return bool(a == b)


@pytest.mark.slow
def test_local_and_dask_engines_give_identical_rows(
    tmp_path: Path, data: Path, robot: Robot, short_reference: Reference, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = write_spec(tmp_path, SMALL_SPEC)
    expected_ids = [c.case_id for c in load_spec(spec).cases()]
    runs = {}
    for engine in ("local", "dask"):
        result = sweep_json(capsys, spec, tmp_path / engine, data, "--engine", engine, "--workers", "2")
        assert set(result) >= CONTRACT_KEYS
        assert (result["cases"], result["done"], result["failed"], result["ran"]) == (16, 16, 0, 16)
        assert (result["engine"], result["workers"]) == (engine, 2)
        assert result["results"] == str(tmp_path / engine / "results.parquet")
        rows = read_results(result["results"])
        assert [r["case_id"] for r in rows] == expected_ids  # one row per case, in the spec's order
        runs[engine] = rows
    for local, dask in zip(runs["local"], runs["dask"], strict=True):
        assert set(local) == set(dask)
        differing = [k for k in local if k not in TIMING_COLUMNS and not same_value(local[k], dask[k])]
        assert not differing, (local["case_id"], differing)

    # the rows hold the experiment's metrics of the case they name: one rebuilt here by hand
    row = next(
        r
        for r in runs["local"]
        if (r["variant"], r["push_arm"], r["push_peak"], r["K_rel_pos_n_per_m"]) == ("entire", "right", 15.0, 1000.0)
    )
    config = ControllerConfig(gains=Gains(K_rel_pos_n_per_m=1000.0))
    push = PushProfile("right", (0.0, 1.0, 0.0), 15.0, 0.5, 1.0)
    pushed = run_episode(robot, short_reference, config, "entire", push, duration_s=1.7)
    free = run_episode(robot, short_reference, config, "entire", None, duration_s=1.7)
    for key, value in metrics(pushed, free, push).items():
        assert same_value(row[key], value), key
    assert row["status"] == "ok" and row["error"] is None and row["sim_s"] == pytest.approx(3.4)
    unpushed = [r for r in runs["local"] if r["push_peak"] == 0.0]
    assert len(unpushed) == 8 and all(r["applied_n"] == 0.0 and r["compliance_m_per_n"] is None for r in unpushed)

    summary = (tmp_path / "local" / "summary.md").read_text()
    headings = (
        "### vft, force",
        "### entire, force",
        "Settings on the front",
        "## Diverged cases: 0",
        "## Failed cases: 0",
    )
    for group in headings:
        assert group in summary
    assert (tmp_path / "local" / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def journal_lines(out: Path) -> list[str]:
    path = out / JOURNAL_NAME
    return path.read_text().splitlines() if path.exists() else []


@pytest.mark.slow
def test_killed_sweep_resumes_and_ends_with_each_case_once(
    tmp_path: Path, data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = write_spec(tmp_path, RESUME_SPEC)
    out = tmp_path / "out"
    proc = sweep(spec, out, data, "--workers", "1")
    deadline = time.monotonic() + 60.0
    while len(journal_lines(out)) < 4 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its pool, mid-run
    proc.communicate(timeout=30)
    before = len(journal_lines(out))
    assert 4 <= before < 24, f"the kill came at {before} of 24 cases"

    result = sweep_json(capsys, spec, out, data, "--workers", "1")
    assert (result["cases"], result["done"], result["failed"]) == (24, 24, 0)
    assert result["ran"] in (24 - before, 24 - before + 1)  # +1: a line the kill cut short is run again
    ids = [json.loads(line)["case_id"] for line in journal_lines(out)]
    assert len(ids) == len(set(ids)) == 24
    rows = read_results(result["results"])
    assert sorted(r["case_id"] for r in rows) == sorted(ids)

    again = sweep_json(capsys, spec, out, data, "--workers", "1")  # a finished sweep does no work
    assert (again["ran"], again["done"]) == (0, 24)
    assert len(journal_lines(out)) == 24


def test_journal_drops_a_line_cut_short_and_appends_after_it(tmp_path: Path) -> None:
    rows = [{"case_id": f"c{i}", "status": "ok", "x": i / 3} for i in range(2)]
    text = "".join(json.dumps(r) + "\n" for r in rows) + '{"case_id": "c2", "sta'
    (tmp_path / JOURNAL_NAME).write_text(text)
    with ResultStore(tmp_path) as store:
        assert list(store.rows) == ["c0", "c1"] and store.rows["c1"]["x"] == 1 / 3
        store.add({"case_id": "c2", "status": "ok", "x": 2.0})
    with ResultStore(tmp_path) as store:
        assert list(store.rows) == ["c0", "c1", "c2"]
    with ResultStore(tmp_path), pytest.raises(StorageError, match="another sweep"), ResultStore(tmp_path):
        pass


BAD_SPECS = [
    ("K_rel_pos = [1000]", "K_rel_pos: unknown parameter; did you mean K_rel_pos_n_per_m?"),
    ("push_peak = [10, 500]", "push_peak"),
    ("push_dir = [[0, 0, 0]]", "push_dir"),
    ("push_dir = [[0, 1]]", "push_dir"),
    ("push_dir = []", "push_dir: an empty list gives no cases"),
    ("variant = ['fast']", "variant"),
    ("load = [11]", "load"),
    ("load = [2.5, 2.504]", "load: 2.504 kg has more than 2 decimals"),
    ("K_q_nm_per_rad = [-1]", "K_q_nm_per_rad"),
    ("vft_translation = ['forces']", "vft_translation"),
    ("push_arm = []", "push_arm"),
    ("push_peak = [10, 10.0]", "push_peak"),
    ("push_peak = [true]", "push_peak"),
    ("redundant = [1]", "redundant"),
    ("push_start = [1, 25]", "push_start: 25 s is after the end of the task"),
]


@pytest.mark.parametrize(("line", "field"), BAD_SPECS, ids=[b[0] for b in BAD_SPECS])
def test_a_bad_grid_value_exits_2_naming_the_field_before_learning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], line: str, field: str
) -> None:
    extra = "" if line.startswith("variant") else "variant = ['entire']\n"
    spec = write_spec(tmp_path, f"[grid]\n{extra}{line}\n")
    empty = tmp_path / "data"
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--data", str(empty)]) == 2
    err = capsys.readouterr().err
    assert field in err and "[grid]" in err, err
    assert not empty.exists() and not (tmp_path / "out").exists()  # nothing learned, nothing written


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("[grid]\npush_peak = [10]\n", "variant is required"),
        ("[grid]\nvariant = 'all'\n[sample]\nn = 6\n", "[sample] n: 6 is more than the grid's 5 cases"),
        ("[grid]\nvariant = 'all'\n[sample]\nn = 2\nseed = -1\n", "[sample] seed"),
        ("[grid]\nvariant = 'all'\n[run]\ntail = 1\n", "[run] tail: unknown key"),
        ("[grid]\nvariant = 'all'\n[run]\ntail_s = -1\n", "[run] tail_s"),
        ("[grids]\nvariant = 'all'\n", "unknown table [grids]"),
        ("[grid]\nvariant = [\n", "not valid TOML"),
    ],
)
def test_a_bad_spec_exits_2_naming_the_table_or_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, field: str
) -> None:
    spec = write_spec(tmp_path, text)
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out")]) == 2
    assert field in capsys.readouterr().err


def test_bad_command_lines_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sweep", str(tmp_path / "missing.toml"), "--out", str(tmp_path)]) == 2
    assert "cannot read spec" in capsys.readouterr().err
    assert main(["sweep", "builtin:nothing", "--out", str(tmp_path)]) == 2
    assert "table_grid" in capsys.readouterr().err  # the message lists the built-in specs
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "builtin:table_grid", "--out", str(tmp_path / "file" / "out")])
    assert exc.value.code == 2 and "--out" in capsys.readouterr().err
    for flags in (
        ["--engine", "local", "--scheduler", "tcp://127.0.0.1:1"],
        ["--engine", "dask", "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"],
        ["--workers", "0"],
        ["--engine", "spark"],
    ):
        with pytest.raises(SystemExit) as exc:
            main(["sweep", "builtin:table_grid", "--out", str(tmp_path / "out"), *flags])
        assert exc.value.code == 2


def test_a_push_after_the_task_exits_2_naming_push_start(
    tmp_path: Path, data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = write_spec(tmp_path, "[grid]\nvariant = 'entire'\npush_start = 12.0\n")  # the stored task is 8 s long
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--data", str(data)]) == 2
    assert "push_start 12 s is after the end of the task (8.0 s)" in capsys.readouterr().err


def test_case_ids_hash_the_parameters_not_their_spelling() -> None:
    a = parse_spec({"grid": {"variant": ["rec"], "push_peak": [10, 20], "K_q_nm_per_rad": 30}}, "a")
    b = parse_spec({"grid": {"K_q_nm_per_rad": [30.0], "push_peak": [10.0, 20.0], "variant": "rec"}}, "b")
    c = parse_spec({"grid": {"variant": ["rec"], "push_peak": [10, 20], "K_q_nm_per_rad": 31}}, "c")
    ids = [case.case_id for case in a.cases()]
    assert ids == [case.case_id for case in b.cases()]
    assert len(set(ids)) == 2 and not set(ids) & {case.case_id for case in c.cases()}
    defaults = parse_spec({"grid": {"variant": "rec", "push_peak": 20}}, "d").cases()[0]
    assert (
        defaults.params["push_start"] == PushProfile().start_s
        and defaults.params["K_q_nm_per_rad"] == Gains().K_q_nm_per_rad
    )


def test_a_sample_is_a_seeded_subset_of_the_grid_in_grid_order() -> None:
    grid = {"variant": "all", "push_peak": [1, 2, 3, 4, 5, 6], "push_arm": "all"}
    full = [c.case_id for c in parse_spec({"grid": grid}, "full").cases()]
    drawn = [c.case_id for c in parse_spec({"grid": grid, "sample": {"n": 12, "seed": 3}}, "s").cases()]
    assert len(full) == 60 and len(set(drawn)) == 12 and set(drawn) <= set(full)
    assert drawn == sorted(drawn, key=full.index)
    assert drawn == [c.case_id for c in parse_spec({"grid": grid, "sample": {"n": 12, "seed": 3}}, "s").cases()]
    assert drawn != [c.case_id for c in parse_spec({"grid": grid, "sample": {"n": 12, "seed": 4}}, "s").cases()]


def test_pareto_front_matches_brute_force(rng: np.random.Generator) -> None:
    x, y = rng.uniform(size=200), rng.uniform(size=200)
    x[:20], y[:20] = x[20:40], y[20:40]  # equal points: neither dominates the other
    x[40:50] = x[50:60]  # equal compliance, different relative error
    dominated = [bool(np.any((x >= x[i]) & (y <= y[i]) & ((x > x[i]) | (y < y[i])))) for i in range(200)]
    front = pareto_front(x, y)
    assert sorted(front.tolist()) == [i for i in range(200) if not dominated[i]]
    assert np.all(np.diff(x[front]) >= 0) and np.all(np.diff(y[front]) >= 0)


def test_the_table_grid_is_a_built_in_spec() -> None:
    assert {"table_grid", "gain_study", "report_set"} <= set(builtin_specs())
    assert all(load_spec(f"builtin:{name}").n_cases > 0 for name in builtin_specs())  # each one checks out
    cases = load_spec("builtin:table_grid").cases()
    assert len({c.case_id for c in cases}) == len(cases)
    assert len({c.params["push_dir"] for c in cases}) == 18
    # 72 pushes; rec and biman once per push and hold setting, vft and entire per translation too
    assert len(cases) == 72 * 2 * (2 + 2 * 3)
    with pytest.raises(SpecError, match="tail_s"):
        parse_spec({"grid": {"variant": "all"}, "run": {"tail_s": "long"}}, "x")


def test_a_case_the_core_refuses_is_a_failed_row_listed_in_the_summary(tmp_path: Path, data: Path) -> None:
    spec = parse_spec({"grid": {"variant": "entire", "push_start": [1.0, 12.0]}, "run": {"tail_s": 0.1}}, "s")
    cases = spec.cases()
    runner = CaseRunner(str(data))  # the stored task is 8 s long: a push at 12 s cannot run
    rows = [runner.run(case) for case in cases]
    assert rows[0]["status"] == "ok" and rows[0]["applied_n"] > 0.0
    assert rows[1]["status"] == "failed" and "push_start 12 s" in rows[1]["error"]
    with ResultStore(tmp_path) as store:
        results = store.write_results(rows)
    assert [r["status"] for r in read_results(results)] == ["ok", "failed"]
    summary, _ = write_summary(tmp_path, spec, rows, results)
    text = summary.read_text()
    assert "1 failed" in text and "## Failed cases: 1" in text and cases[1].case_id in text


def test_without_pyarrow_the_rows_go_to_csv_exactly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rows = [
        {"case_id": "a", "status": "ok", "push_dir": (0.0, 1.0, 0.0), "x_m": 1 / 3, "diverged": False},
        {"case_id": "b", "status": "failed", "error": "no", "push_dir": (1.0, 0.0, 0.0), "x_m": None},
    ]
    with ResultStore(tmp_path) as store:
        parquet = store.write_results(rows)
        monkeypatch.setattr("app.sweep.store.results_format", lambda: "csv")
        path = store.write_results(rows)
    assert path.name == "results.csv" and not parquet.exists()  # no stale file of the other format
    back = read_results(path)
    assert float(back[0]["x_m"]) == 1 / 3 and back[1]["x_m"] == "" and json.loads(back[0]["push_dir"]) == [0, 1, 0]
    assert list(back[0])[:3] == ["case_id", "status", "error"]


def test_a_worker_whose_warm_up_fails_says_why_instead_of_that_it_died(tmp_path: Path) -> None:
    """A pool's initializer that raises only breaks the pool ("a worker process died"); the reason must
    reach the sweep."""
    from app.sweep.engines import LocalEngine, SweepAbortedError

    not_a_folder = tmp_path / "data"
    not_a_folder.write_text("a file where the data folder should be")
    case = parse_spec({"grid": {"variant": "entire"}}, "s").cases()[0]
    engine = LocalEngine(1, str(not_a_folder), [(2.5, False)])
    try:
        with pytest.raises(SweepAbortedError, match="could not load the sweep's CMPs") as raised:
            engine.result(engine.submit(case))
        assert "died" not in str(raised.value) and "StorageError: data folder" in str(raised.value)
    finally:
        engine.close()
