"""The abuse findings of issue 17 on exports and the data folder, reproduced the way they were found.

- Four MCAP plus four figure exports of a 10.7k-row run at once: one build per artefact, cached on
  disk, and the web process's memory stays within 200 MB of where it was.
- A build whose client leaves is cancelled (its process killed); a 2 MB note neither stalls the
  figure nor the server's exit.
- CSV downloads stream from disk (memory does not grow with the file).
- Bad files (deeply nested JSON: RecursionError) list the run as broken and answer 409, never 500.
- A ``runs/<id>.csv`` symlink that leads out of the data folder is never served.

The app runs in this process (tests/inprocess.py), without a loop: the exports need none.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from inprocess import Served, served_app
from serving import came_true

from app.bench.server import rss_bytes
from app.robot import Robot
from app.server import artefacts
from app.server.columns import GAIN_NAMES, RunLayout
from app.server.runlog import RunStore, new_run_id, write_json_atomic

ROWS = 10_700  # the run of the report
MIB = 1024 * 1024


def write_run(store: RunStore, joint_names: tuple[str, ...], rows: int, note: str = "") -> str:
    """A finished run of ``rows`` rows in the real column layout: smooth signals, a few flag intervals
    (like a recorded run: a drag and a push), unit quaternions."""
    layout = RunLayout(joint_names)
    names = layout.names
    t_s = np.arange(rows) * 0.01
    phase = np.linspace(0.0, 2.0 * np.pi, len(names))
    values = 0.05 * np.sin(0.5 * t_s[:, None] + phase[None, :])
    index = {n: i for i, n in enumerate(names)}
    values[:, index["t_s"]] = t_s
    on = ((t_s % 20.0) > 12.0) & ((t_s % 20.0) < 15.0)  # one interval every 20 s
    steady = {"episode": 0.0, "vft_translation": 0.0, "playing": 1.0, "safety_stop": 0.0}
    for name, i in index.items():
        if name.startswith("tcp_quat"):
            values[:, i] = 1.0 if name.endswith(".w") else 0.0
        elif name.startswith(("push_on", "drag_on")):
            values[:, i] = on
        elif name.endswith("_on") or name in GAIN_NAMES:
            values[:, i] = 1.0
        elif name in steady:
            values[:, i] = steady[name]
    run_id = new_run_id()
    with store.csv_path(run_id).open("w") as f:
        f.write(",".join(names) + "\n")
        np.savetxt(f, values, fmt="%.6g", delimiter=",")
    meta = {
        "run_id": run_id,
        "status": "stopped",
        "started_utc": "2026-01-01T00:00:00+00:00",
        "stopped_utc": "2026-01-01T00:01:47+00:00",
        "decimation": 10,
        "rows": rows,
        "dropped_rows": 0,
        "note": note,
        "columns": layout.describe(),
    }
    write_json_atomic(store.meta_path(run_id), meta)
    return run_id


@pytest.fixture(scope="module")
def joint_names() -> tuple[str, ...]:
    return tuple(Robot().joint_names)


@pytest.fixture()
def served(tmp_path: Path) -> Iterator[Served]:
    with served_app(tmp_path) as s:
        yield s


class Children:
    """The build processes the server starts (asyncio.create_subprocess_exec watched)."""

    def __init__(self) -> None:
        self.procs: list[Any] = []


@pytest.fixture()
def children(monkeypatch: pytest.MonkeyPatch) -> Children:
    seen = Children()
    original = asyncio.create_subprocess_exec

    async def watched(*args: Any, **kwargs: Any) -> Any:
        proc = await original(*args, **kwargs)
        seen.procs.append(proc)
        return proc

    monkeypatch.setattr(asyncio, "create_subprocess_exec", watched)
    return seen


class RssPeak:
    """The peak RSS of this process (the web process here) while the block runs, sampled every 20 ms."""

    def __init__(self) -> None:
        self.start = self.peak = rss_bytes()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, rss_bytes())

    def __enter__(self) -> RssPeak:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


@pytest.mark.slow
def test_four_mcap_and_four_figure_exports_at_once_build_each_once_within_200_mb(
    served: Served, joint_names: tuple[str, ...], children: Children
) -> None:
    run_id = write_run(served.state.runs, joint_names, ROWS)

    async def fetch(client: httpx.AsyncClient, url: str) -> tuple[int, str, bytes]:
        """(status, digest, first bytes): the clients share the server's process here, so they keep no
        body in memory and the RSS measures what the server holds."""
        async with client.stream("GET", url) as r:
            digest, head = hashlib.sha256(), b""
            async for chunk in r.aiter_bytes():
                head = head or chunk[:8]
                digest.update(chunk)
            return r.status_code, digest.hexdigest(), head

    async def eight() -> list[tuple[int, str, bytes]]:
        async with httpx.AsyncClient(base_url=served.base, timeout=300.0) as client:
            urls = [f"/api/runs/{run_id}/mcap"] * 4 + [f"/api/runs/{run_id}/figure.png"] * 4
            return await asyncio.gather(*(fetch(client, u) for u in urls))

    with RssPeak() as rss:
        answers = asyncio.run(eight())
    assert [status for status, _, _ in answers] == [200] * 8, answers
    assert len({d for _, d, _ in answers[:4]}) == 1 and len({d for _, d, _ in answers[4:]}) == 1
    assert answers[0][2][:8] == b"\x89MCAP0\r\n" and answers[4][2][:4] == b"\x89PNG"
    assert len(children.procs) == 2  # one build per artefact, whatever the number of clients
    assert (rss.peak - rss.start) / MIB <= 200.0, f"the web process grew by {(rss.peak - rss.start) / MIB:.0f} MiB"
    cached = sorted(p.name for p in (served.state.runs.folder / "exports").iterdir())
    assert len(cached) == 2 and all(name.startswith(run_id) for name in cached), cached
    # built once: a later request is answered from the cache, with no new build
    again = httpx.get(f"{served.base}/api/runs/{run_id}/mcap", timeout=60.0)
    assert again.status_code == 200 and hashlib.sha256(again.content).hexdigest() == answers[0][1]
    assert len(children.procs) == 2


def test_a_build_is_cancelled_when_its_client_leaves(
    served: Served, joint_names: tuple[str, ...], children: Children
) -> None:
    run_id = write_run(served.state.runs, joint_names, ROWS)
    with pytest.raises(httpx.ReadTimeout):  # the client gives up while the figure is being drawn
        httpx.get(f"{served.base}/api/runs/{run_id}/figure.png", timeout=httpx.Timeout(10.0, read=0.5))
    assert came_true(lambda: len(children.procs) == 1, 10.0)
    child = children.procs[0]
    assert came_true(lambda: child.returncode is not None, 30.0), "the build went on after its client left"
    assert child.returncode < 0  # killed, not finished
    assert not list((served.state.runs.folder / "exports").glob("*")), "a cancelled build left a file"


@pytest.mark.slow
def test_a_2_mb_note_neither_stalls_the_figure_nor_the_servers_exit(
    tmp_path: Path, joint_names: tuple[str, ...], children: Children
) -> None:
    store = RunStore(tmp_path / "runs")
    short = write_run(store, joint_names, 300, note="x" * (2 * MIB))  # as a hand-edited metadata file
    long = write_run(store, joint_names, ROWS, note="y" * (2 * MIB))
    with served_app(tmp_path) as served:
        figure = httpx.get(f"{served.base}/api/runs/{short}/figure.png", timeout=120.0)
        assert figure.status_code == 200 and figure.content[:4] == b"\x89PNG"
        request = threading.Thread(
            target=lambda: httpx.get(f"{served.base}/api/runs/{long}/figure.png", timeout=120.0), daemon=True
        )
        request.start()
        assert came_true(lambda: len(children.procs) == 2, 30.0)
        served.server.should_exit = True  # stop the server while the long figure is being drawn
        served.thread.join(timeout=30.0)
        assert not served.thread.is_alive(), "a figure build blocked the server's exit"
    child = children.procs[1]
    assert came_true(lambda: child.returncode is not None, 30.0), "the build outlived the server"


def test_csv_downloads_stream_from_disk(served: Served, joint_names: tuple[str, ...]) -> None:
    store = served.state.runs
    run_id = write_run(store, joint_names, 100)
    path = store.csv_path(run_id)
    with path.open("a") as f:  # grow it to ~60 MB, and end it with a partial line (a killed writer)
        line = path.read_text().splitlines()[1] + "\n"
        f.write(line * (60 * MIB // len(line)))
        f.write("0.1,0.2,")
    size = path.stat().st_size
    received = 0
    last = b""
    with RssPeak() as rss, httpx.stream("GET", f"{served.base}/api/runs/{run_id}/csv", timeout=60.0) as r:
        assert r.status_code == 200
        for chunk in r.iter_bytes():
            received += len(chunk)
            last = chunk
    assert received == size - len("0.1,0.2,") and last.endswith(b"\n")
    assert (rss.peak - rss.start) / MIB < 30.0, f"the download held {(rss.peak - rss.start) / MIB:.0f} MiB"


def test_a_deeply_nested_metadata_file_lists_the_run_as_broken_and_answers_409(
    served: Served, joint_names: tuple[str, ...]
) -> None:
    store = served.state.runs
    good = write_run(store, joint_names, 10)
    bad = write_run(store, joint_names, 10)
    store.meta_path(bad).write_text("[" * 100_000 + "]" * 100_000)  # json.loads: RecursionError
    listing = httpx.get(f"{served.base}/api/runs", timeout=10.0)
    assert listing.status_code == 200, listing.text
    body = listing.json()
    assert [r["run_id"] for r in body["runs"]] == [good]
    assert [b["name"] for b in body["broken"]] == [f"{bad}.json"] and "nested" in body["broken"][0]["reason"]
    for route in ("", "/csv", "/mcap", "/figure.png"):
        r = httpx.get(f"{served.base}/api/runs/{bad}{route}", timeout=30.0)
        assert r.status_code == 409, (route, r.status_code, r.text[:200])


def test_a_csv_symlink_out_of_the_data_folder_is_never_served(
    served: Served, joint_names: tuple[str, ...], tmp_path_factory: pytest.TempPathFactory
) -> None:
    store = served.state.runs
    run_id = write_run(store, joint_names, 10)
    secret = tmp_path_factory.mktemp("elsewhere") / "secret.csv"
    secret.write_text("t_s,secret\n1,987654321\n")  # a value no run id or message holds by chance
    store.csv_path(run_id).unlink()
    os.symlink(secret, store.csv_path(run_id))
    for route in ("/csv", "/mcap", "/figure.png"):
        r = httpx.get(f"{served.base}/api/runs/{run_id}{route}", timeout=30.0)
        assert r.status_code == 409 and "987654321" not in r.text, (route, r.status_code, r.text[:200])
    meta_link = store.meta_path(run_id)
    outside = secret.with_suffix(".json")
    outside.write_text(json.dumps(json.loads(meta_link.read_text())))
    meta_link.unlink()
    os.symlink(outside, meta_link)  # the metadata itself through a link out of the folder
    listed = httpx.get(f"{served.base}/api/runs", timeout=10.0).json()
    assert run_id not in [r["run_id"] for r in listed["runs"]]
    assert httpx.get(f"{served.base}/api/runs/{run_id}", timeout=10.0).status_code == 409


@pytest.mark.slow
def test_builds_wait_their_turn_and_refuse_beyond_the_queue(
    served: Served, joint_names: tuple[str, ...], children: Children, monkeypatch: pytest.MonkeyPatch
) -> None:
    """More export requests than may wait get 429 at once (with Retry-After), the others their file."""
    monkeypatch.setattr(artefacts, "MAX_WAITING", 2)
    served.app.state.artefacts = artefacts.ArtefactBuilder(served.state.runs, max_waiting=2)
    runs = [write_run(served.state.runs, joint_names, 2000) for _ in range(4)]

    async def four() -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=served.base, timeout=300.0) as client:
            return await asyncio.gather(*(client.get(f"/api/runs/{r}/mcap") for r in runs))

    answers = asyncio.run(four())
    codes = [r.status_code for r in answers]
    assert sorted(codes) == [200, 200, 429, 429], codes
    assert all(r.headers.get("retry-after") for r in answers if r.status_code == 429)
    assert len(children.procs) == 2


def test_metadata_nested_deeper_than_ours_is_broken_not_served(served: Served, joint_names: tuple[str, ...]) -> None:
    """JSON the parser reads, but nested 900 deep (a response model would recurse through it)."""
    store = served.state.runs
    run_id = write_run(store, joint_names, 10)
    meta = json.loads(store.meta_path(run_id).read_text())
    meta["extra"] = json.loads("[" * 900 + "]" * 900)
    store.meta_path(run_id).write_text(json.dumps(meta))
    body = httpx.get(f"{served.base}/api/runs", timeout=10.0).json()
    assert [b["name"] for b in body["broken"]] == [f"{run_id}.json"], body
    assert httpx.get(f"{served.base}/api/runs/{run_id}", timeout=10.0).status_code == 409


def test_a_start_refused_by_a_full_disk_leaves_no_file_behind(tmp_path: Path, joint_names: tuple[str, ...]) -> None:
    """The disk fills up as the recording starts (file size limit: writes fail as on a full disk)."""
    import resource
    import signal

    from app.server.runlog import RunLimits, RunRecorder

    store = RunStore(tmp_path / "runs", RunLimits(min_free_bytes=0))
    columns = RunLayout(joint_names).columns
    previous_signal = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write beyond the limit fails (EFBIG)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (16, hard))
    try:
        with pytest.raises(OSError):
            RunRecorder(store, columns, {"note": "full disk"})
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous_signal)
    assert list(store.folder.iterdir()) == []
    assert store.listing() == ([], [])


def test_a_run_still_recording_is_not_exported_but_its_csv_is_served(
    served: Served, joint_names: tuple[str, ...], children: Children
) -> None:
    """Its CSV changes every moment: each export would be a new build (found while fuzzing)."""
    store = served.state.runs
    run_id = write_run(store, joint_names, 50)
    meta = json.loads(store.meta_path(run_id).read_text())
    write_json_atomic(store.meta_path(run_id), {**meta, "status": "recording", "stopped_utc": None})
    for route in ("/mcap", "/figure.png"):
        r = httpx.get(f"{served.base}/api/runs/{run_id}{route}", timeout=30.0)
        assert r.status_code == 409 and "still recording" in r.json()["detail"], (route, r.text[:200])
    assert children.procs == []
    assert httpx.get(f"{served.base}/api/runs/{run_id}/csv", timeout=30.0).status_code == 200
