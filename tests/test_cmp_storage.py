"""CMP.save / CMP.load: exact round trip, corruption detection, model hash, atomic writes."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.cmp import CMP, SCHEMA_VERSION
from app.errors import ModelMismatchError, StorageError


def _make_cmp(load_kg: float = 1.25, model_hash: str = "hash-a") -> CMP:
    t = np.arange(601) * 0.01
    s = t / t[-1]
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    q = np.stack([0.5 * mj, -0.2 + 0.3 * np.sin(np.pi * s) ** 4], axis=1)
    tau = load_kg * 9.81 * np.stack([0.3 + 0.1 * np.cos(np.pi * s), 0.2 * np.sin(2 * np.pi * s)], axis=1)
    return CMP.fit(
        t,
        q,
        tau,
        load_kg=load_kg,
        model_hash=model_hash,
        joint_names=("left_a1", "left_a2"),
        n_kernels_q=20,
        n_kernels_tau=15,
        meta={"arm": "left", "recorded_hz": 100},
    )


@pytest.fixture(scope="module")
def cmp() -> CMP:
    return _make_cmp()


def _read_raw(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def _write_raw(path: Path, arrays: dict[str, Any]) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).tobytes()


def test_round_trip_is_exact(cmp: CMP, tmp_path: Path) -> None:
    path = tmp_path / "cmp.npz"
    cmp.save(path)
    back = CMP.load(path, expected_model_hash="hash-a")
    for a, b in [
        (cmp.dmp.w, back.dmp.w),
        (cmp.dmp.y0, back.dmp.y0),
        (cmp.dmp.g, back.dmp.g),
        (cmp.torque_w, back.torque_w),
        (cmp.torque_c, back.torque_c),
        (cmp.torque_h, back.torque_h),
    ]:
        assert a.dtype == b.dtype and a.shape == b.shape and _bits(a) == _bits(b)
    assert (back.dmp.tau_s, back.dmp.alpha_z, back.dmp.beta_z, back.dmp.alpha_x) == (
        cmp.dmp.tau_s,
        cmp.dmp.alpha_z,
        cmp.dmp.beta_z,
        cmp.dmp.alpha_x,
    )
    assert back.duration_s == cmp.duration_s and back.load_kg == cmp.load_kg
    assert back.model_hash == cmp.model_hash and back.created_utc == cmp.created_utc
    assert back.joint_names == cmp.joint_names
    assert back.fit_rms == cmp.fit_rms and back.meta == cmp.meta
    np.testing.assert_array_equal(back.tabulate(0.01).q_d, cmp.tabulate(0.01).q_d)
    assert not list(tmp_path.glob("*.tmp"))


def test_metadata_is_readable_json(cmp: CMP, tmp_path: Path) -> None:
    path = tmp_path / "cmp.npz"
    cmp.save(path)
    md = json.loads(str(_read_raw(path)["metadata"]))
    assert md["schema_version"] == SCHEMA_VERSION
    assert md["n_kernels_q"] == 20 and md["n_kernels_tau"] == 15 and md["n_joints"] == 2
    assert md["model_hash"] == "hash-a" and md["joint_names"] == ["left_a1", "left_a2"]
    assert set(md["fit_rms"]) == {"q_rad", "tau_nm"}


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nothing.npz"
    with pytest.raises(StorageError, match="no CMP file") as info:
        CMP.load(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("keep", [0.5, 0.1, 0.95])
def test_truncated_file(cmp: CMP, tmp_path: Path, keep: float) -> None:
    path = tmp_path / "cmp.npz"
    cmp.save(path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(StorageError, match="corrupt") as info:
        CMP.load(path)
    assert str(path) in str(info.value)


def test_garbage_file(tmp_path: Path) -> None:
    path = tmp_path / "cmp.npz"
    path.write_bytes(b"this is not a zip archive at all" * 10)
    with pytest.raises(StorageError, match="not a readable"):
        CMP.load(path)


def test_flipped_bytes_never_escape_as_other_errors(cmp: CMP, tmp_path: Path) -> None:
    """Damage inside the archive must be a StorageError (or, if harmless, load fine)."""
    path = tmp_path / "cmp.npz"
    cmp.save(path)
    good = path.read_bytes()
    rng = np.random.default_rng(7)
    n_errors = 0
    for pos in rng.integers(0, len(good), size=40):
        damaged = bytearray(good)
        damaged[pos] ^= 0xFF
        path.write_bytes(bytes(damaged))
        try:
            CMP.load(path)
        except StorageError:
            n_errors += 1
    assert n_errors > 0


def _tamper(cmp: CMP, tmp_path: Path, **changes: Any) -> Path:
    path = tmp_path / "cmp.npz"
    cmp.save(path)
    raw = _read_raw(path)
    for key, value in changes.items():
        if value is None:
            del raw[key]
        else:
            raw[key] = value
    _write_raw(path, raw)
    return path


def test_wrong_array_shape(cmp: CMP, tmp_path: Path) -> None:
    path = _tamper(cmp, tmp_path, torque_w=np.zeros((2, 14)))
    with pytest.raises(StorageError, match=r"'torque_w' has shape \(2, 14\), expected \(2, 15\)"):
        CMP.load(path)


def test_nan_in_weights(cmp: CMP, tmp_path: Path) -> None:
    w = np.array(cmp.dmp.w)
    w[1, 3] = np.nan
    path = _tamper(cmp, tmp_path, dmp_w=w)
    with pytest.raises(StorageError, match="'dmp_w' contains non-finite"):
        CMP.load(path)


def test_missing_array(cmp: CMP, tmp_path: Path) -> None:
    path = _tamper(cmp, tmp_path, dmp_g=None)
    with pytest.raises(StorageError, match="missing array"):
        CMP.load(path)


def test_wrong_dtype(cmp: CMP, tmp_path: Path) -> None:
    path = _tamper(cmp, tmp_path, dmp_y0=np.asarray(cmp.dmp.y0, dtype=np.float32))
    with pytest.raises(StorageError, match="dtype"):
        CMP.load(path)


def _with_metadata(cmp: CMP, tmp_path: Path, **md_changes: Any) -> Path:
    md = json.loads(json.dumps(cmp._metadata()))
    md.update(md_changes)
    return _tamper(cmp, tmp_path, metadata=np.array(json.dumps(md)))


def test_wrong_schema_version(cmp: CMP, tmp_path: Path) -> None:
    path = _with_metadata(cmp, tmp_path, schema_version=SCHEMA_VERSION + 1)
    with pytest.raises(StorageError, match="schema_version"):
        CMP.load(path)


def test_inconsistent_counts(cmp: CMP, tmp_path: Path) -> None:
    path = _with_metadata(cmp, tmp_path, joint_names=["only_one"])
    with pytest.raises(StorageError, match="joint_names"):
        CMP.load(path)
    path = _with_metadata(cmp, tmp_path, n_kernels_q=21)
    with pytest.raises(StorageError, match="dmp_w"):
        CMP.load(path)


def test_bad_metadata_json(cmp: CMP, tmp_path: Path) -> None:
    path = _tamper(cmp, tmp_path, metadata=np.array("{not json"))
    with pytest.raises(StorageError, match="JSON"):
        CMP.load(path)


def test_model_hash_mismatch(cmp: CMP, tmp_path: Path) -> None:
    path = tmp_path / "cmp.npz"
    cmp.save(path)
    with pytest.raises(ModelMismatchError) as info:
        CMP.load(path, expected_model_hash="hash-b")
    msg = str(info.value)
    assert "recorded for model hash-a" in msg and "this model is hash-b" in msg
    assert "python -m app learn" in msg
    assert CMP.load(path, expected_model_hash="hash-a").model_hash == "hash-a"
    assert CMP.load(path).model_hash == "hash-a"


def test_failed_write_keeps_previous_file(cmp: CMP, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "cmp.npz"
    cmp.save(path)
    before = path.read_bytes()
    other = _make_cmp(load_kg=3.0)

    def crash_mid_write(file: Any, *args: Any, **kwargs: Any) -> None:
        file.write(b"PK\x03\x04 half an archive")
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(np, "savez", crash_mid_write)
    with pytest.raises(StorageError, match="disk full") as info:
        other.save(path)
    assert str(path) in str(info.value)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert CMP.load(path).load_kg == cmp.load_kg
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cmp.npz"]  # no temp file left


def test_failed_rename_keeps_previous_file(cmp: CMP, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "cmp.npz"
    cmp.save(path)
    before = path.read_bytes()

    def refuse(src: Any, dst: Any) -> None:
        raise PermissionError("rename refused (simulated)")

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(StorageError):
        _make_cmp(load_kg=2.0).save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cmp.npz"]


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root ignores directory permissions")
def test_read_only_directory(cmp: CMP, tmp_path: Path) -> None:
    path = tmp_path / "cmp.npz"
    cmp.save(path)
    before = path.read_bytes()
    tmp_path.chmod(0o500)
    try:
        with pytest.raises(StorageError):
            _make_cmp(load_kg=2.0).save(path)
    finally:
        tmp_path.chmod(0o700)
    assert path.read_bytes() == before


def test_save_into_missing_folder(cmp: CMP, tmp_path: Path) -> None:
    with pytest.raises(StorageError, match="cannot write"):
        cmp.save(tmp_path / "no" / "such" / "dir" / "cmp.npz")


def test_overwrite_with_new_cmp(cmp: CMP, tmp_path: Path) -> None:
    path = tmp_path / "cmp.npz"
    cmp.save(path)
    _make_cmp(load_kg=2.5).save(path)
    assert CMP.load(path).load_kg == 2.5


def test_processes_checking_one_data_folder_at_once_never_see_each_others_probe(tmp_path: Path) -> None:
    """A sweep's workers all check the data folder as they start; one's check must not fail another's."""
    from concurrent.futures import ThreadPoolExecutor

    from app.cmp.store import writable_folder

    folder = tmp_path / "shared"

    def check(_: int) -> Path:
        for _ in range(200):
            writable_folder(folder, "data folder")
        return folder

    with ThreadPoolExecutor(max_workers=8) as pool:
        assert all(p == folder for p in pool.map(check, range(8)))
    assert [p.name for p in folder.iterdir()] == []  # every probe was removed
