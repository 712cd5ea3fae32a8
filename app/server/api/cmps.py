"""Routes tagged ``cmps``: the stored CMPs (list, detail with weights, sampled trajectory, the file)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse

from app.cmp import CMP
from app.errors import BimanualCmpError, InputError, UnknownNameError
from app.server.api.common import State, scrub_paths
from app.server.api.schemas import (
    ERROR_RESPONSES,
    CMPDetail,
    CMPFileProblem,
    CMPInfo,
    CMPListResponse,
    CMPTrajectory,
    CMPWeights,
    ErrorResponse,
)
from app.server.runlog import reason_of
from app.server.state import ServerState

#: Stored CMP files the API serves: exactly the names app.learning.cmp_filename produces (stem).
CMP_NAME_PATTERN = re.compile(r"^cmp_[67]dof_\d{1,3}\.\d{2}kg$")
CmpName = Annotated[str, PathParam(max_length=64, description="a CMP name from GET /api/cmps")]

router = APIRouter(prefix="/api", tags=["cmps"])


class CMPCache:
    """Loaded CMPs by (file name, mtime, size), one entry per file; owned by one app."""

    def __init__(self) -> None:
        self._cmps: dict[tuple[str, int, int], CMP] = {}

    def load(self, path: Path) -> CMP:
        st = path.stat()
        key = (path.name, st.st_mtime_ns, st.st_size)
        cached = self._cmps.get(key)
        if cached is None:
            cached = CMP.load(path)
            for old in [k for k in self._cmps if k[0] == path.name]:
                del self._cmps[old]
            self._cmps[key] = cached
        return cached


def check_cmp_name(name: str) -> str:
    """Return name if it is a stored CMP's name as this program writes them, else InputError."""
    if not CMP_NAME_PATTERN.fullmatch(name):
        raise InputError(f"{name!r} is not a CMP name (expected e.g. cmp_6dof_2.50kg)")
    return name


def known_cmps(state: ServerState) -> list[str]:
    return sorted(p.stem for p in state.data_dir.glob("cmp_*.npz") if CMP_NAME_PATTERN.fullmatch(p.stem))


def cache_of(request: Request) -> CMPCache:
    cache: CMPCache = request.app.state.cmp_cache
    return cache


def stored_cmp(state: ServerState, cache: CMPCache, name: str) -> tuple[Path, CMP]:
    path = state.data_dir / f"{check_cmp_name(name)}.npz"
    if not path.is_file():
        raise UnknownNameError("CMP", name, known_cmps(state))
    return path, cache.load(path)


def cmp_info(state: ServerState, name: str, path: Path, cmp: CMP) -> CMPInfo:
    s = state.session
    rms_q = cmp.fit_rms.get("q_rad")
    rms_tau = cmp.fit_rms.get("tau_nm")
    return CMPInfo(
        name=name,
        file=path.name,
        size_bytes=path.stat().st_size,
        load_kg=cmp.load_kg,
        duration_s=cmp.duration_s,
        n_joints=cmp.n_joints,
        n_kernels_q=cmp.n_kernels_q,
        n_kernels_tau=cmp.n_kernels_tau,
        model_hash=cmp.model_hash,
        model_matches=None if s is None else cmp.model_hash == s.robot.model_hash,
        active=state.extra.get("cmp_file") == path.name,
        created_utc=cmp.created_utc,
        fit_rms_max_q_rad=max(rms_q) if rms_q else None,
        fit_rms_max_tau_nm=max(rms_tau) if rms_tau else None,
    )


@router.get("/cmps", response_model=CMPListResponse)
def list_cmps(state: State, request: Request) -> CMPListResponse:
    """The stored CMPs in the data folder (files that cannot be read are listed with the reason)."""
    cmps, invalid = [], []
    cache = cache_of(request)
    for name in known_cmps(state):
        path = state.data_dir / f"{name}.npz"
        try:
            cmps.append(cmp_info(state, name, path, cache.load(path)))
        except BimanualCmpError as exc:
            invalid.append(CMPFileProblem(name=name, reason=scrub_paths(state, str(exc))))
        except OSError as exc:
            invalid.append(CMPFileProblem(name=name, reason=reason_of(exc)))
    return CMPListResponse(cmps=cmps, invalid=invalid)


@router.get("/cmps/{name}", response_model=CMPDetail, responses=ERROR_RESPONSES)
def get_cmp(state: State, request: Request, name: CmpName) -> CMPDetail:
    """One stored CMP with its weights."""
    path, cmp = stored_cmp(state, cache_of(request), name)
    d = cmp.dmp
    return CMPDetail(
        info=cmp_info(state, name, path, cmp),
        joint_names=list(cmp.joint_names),
        fit_rms=cmp.fit_rms,
        meta=cmp.meta,
        weights=CMPWeights(
            dmp_w=d.w.tolist(),
            dmp_y0=d.y0.tolist(),
            dmp_g=d.g.tolist(),
            dmp_tau_s=d.tau_s,
            dmp_alpha_z=d.alpha_z,
            dmp_beta_z=d.beta_z,
            dmp_alpha_x=d.alpha_x,
            torque_w=cmp.torque_w.tolist(),
            torque_c=cmp.torque_c.tolist(),
            torque_h=cmp.torque_h.tolist(),
        ),
    )


@router.get("/cmps/{name}/trajectory", response_model=CMPTrajectory, responses=ERROR_RESPONSES)
def get_cmp_trajectory(
    state: State,
    request: Request,
    name: CmpName,
    dt_s: Annotated[float, Query(ge=0.01, le=10.0, allow_inf_nan=False, description="sample step [s]")] = 0.05,
) -> CMPTrajectory:
    """A stored CMP sampled every dt_s: t, q_d(t), tau_f(t)."""
    _, cmp = stored_cmp(state, cache_of(request), name)
    table = cmp.tabulate(min(dt_s, cmp.duration_s))
    return CMPTrajectory(
        name=name,
        dt_s=dt_s,
        joint_names=list(cmp.joint_names),
        t_s=table.t_s.tolist(),
        q_d=table.q_d.tolist(),
        tau_f=table.tau_f.tolist(),
    )


@router.get(
    "/cmps/{name}/npz",
    response_class=FileResponse,
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "the stored file (numpy .npz)"},
        **ERROR_RESPONSES,
        404: {"model": ErrorResponse},
    },
)
def get_cmp_npz(state: State, request: Request, name: CmpName) -> FileResponse:
    """Download a stored CMP file (it is checked to load first)."""
    path, _ = stored_cmp(state, cache_of(request), name)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)
