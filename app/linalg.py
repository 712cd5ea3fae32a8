"""Small dense linear algebra and SO(3) helpers, compiled with numba (below kinematics, the plant and the law).

    matmul, matvec, matTvec   products of small matrices as loops (no BLAS call per product)
    matvec_into, matTvec_into the same products written into a given array (no allocation)
    dot                       the dot product of two vectors, as a loop (the same reason)
    cross3                    the cross product of 3-vectors
    copy_into, add_into       dst[:] = src and dst += src for vectors, without numba's slice assignment (see there)
    half_way_rotation         the principal square root of a rotation (half the angle)
    lu_solve                  x = A^-1 b for a small square A, Gaussian elimination as a loop
    damped_pinv_solve         x = J^+ b, damped least squares near a singularity (SIGMA_MIN)

Nothing here knows about robots or tasks; app.kinematics builds the paper's task math on it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

Vec = np.ndarray
Mat = np.ndarray

#: The default singular value below which damped_pinv_solve damps [J units].
SIGMA_MIN = 0.02


@njit(cache=True)
def matmul(A: Mat, B: Mat) -> Mat:
    """A B for small dense matrices, as compiled loops.

    The 1 kHz law multiplies 3x3 to 12x12 matrices; numba's ``@`` sends each product to BLAS, whose
    per-call overhead (about 0.25 us) is several times the arithmetic. These three helpers are the
    same products written as loops; the tests compare them with numpy's.
    """
    n, m, p = A.shape[0], A.shape[1], B.shape[1]
    out = np.zeros((n, p))
    for i in range(n):
        for k in range(m):
            a = A[i, k]
            for j in range(p):
                out[i, j] += a * B[k, j]
    return out


@njit(cache=True)
def matvec(A: Mat, x: Vec) -> Vec:
    """A x for a small dense matrix (see matmul)."""
    out = np.empty(A.shape[0])
    matvec_into(out, A, x)
    return out


@njit(cache=True)
def matvec_into(out: Vec, A: Mat, x: Vec) -> None:
    """out = A x, written into out (a view into a bigger array, say): no array allocated (see matmul)."""
    n, m = A.shape
    for i in range(n):
        acc = 0.0
        for k in range(m):
            acc += A[i, k] * x[k]
        out[i] = acc


@njit(cache=True)
def matTvec(A: Mat, x: Vec) -> Vec:
    """A^T x for a small dense matrix (see matmul)."""
    out = np.empty(A.shape[1])
    matTvec_into(out, A, x)
    return out


@njit(cache=True)
def matTvec_into(out: Vec, A: Mat, x: Vec) -> None:
    """out = A^T x, written into out (see matvec_into)."""
    n, m = A.shape
    for i in range(m):
        out[i] = 0.0
    for k in range(n):
        xk = x[k]
        for i in range(m):
            out[i] += A[k, i] * xk


@njit(cache=True)
def dot(a: Vec, b: Vec) -> float:
    """a . b for vectors of one length, as a loop (see matmul: numba's ``@`` on vectors calls BLAS, and
    its wrapper compiles in every process that first uses it, a second on a first start)."""
    acc = 0.0
    for k in range(a.shape[0]):
        acc += a[k] * b[k]
    return acc


@njit(cache=True)
def cross3(a: Vec, b: Vec) -> Vec:
    """a x b for 3-vectors."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def copy_into(dst: Vec, src: Vec) -> None:
    """dst[:] = src for vectors of one length (dst a view into a bigger array, say), as a loop.

    numba compiles an array's slice assignment with an error message that formats both shapes, and
    that formatting is a dozen string functions compiled anew in every process (seconds on a cold
    start); this loop compiles in a fraction of that, once, and numba caches it.
    """
    if dst.shape[0] != src.shape[0]:
        raise ValueError("copy_into: the two vectors differ in length")
    for j in range(src.shape[0]):
        dst[j] = src[j]


@njit(cache=True)
def add_into(dst: Vec, src: Vec) -> None:
    """dst += src for vectors of one length (dst a view into a bigger array, say), as a loop (see copy_into)."""
    if dst.shape[0] != src.shape[0]:
        raise ValueError("add_into: the two vectors differ in length")
    for j in range(src.shape[0]):
        dst[j] += src[j]


@njit(cache=True)
def half_way_rotation(R: Mat) -> Mat:
    """The principal square root of a rotation: the same axis, half the angle (angle in [0, pi]).

    Through the unit quaternion of R (the largest of its four components first, so it is accurate at
    every angle), whose square root is (q + 1) / |q + 1| once q is chosen with w >= 0.
    """
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr >= R[0, 0] and tr >= R[1, 1] and tr >= R[2, 2]:
        w = 0.5 * np.sqrt(max(1.0 + tr, 0.0))
        x, y, z = (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)
    elif R[0, 0] >= R[1, 1] and R[0, 0] >= R[2, 2]:
        x = 0.5 * np.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        w, y, z = (R[2, 1] - R[1, 2]) / (4 * x), (R[0, 1] + R[1, 0]) / (4 * x), (R[0, 2] + R[2, 0]) / (4 * x)
    elif R[1, 1] >= R[2, 2]:
        y = 0.5 * np.sqrt(max(1.0 - R[0, 0] + R[1, 1] - R[2, 2], 0.0))
        w, x, z = (R[0, 2] - R[2, 0]) / (4 * y), (R[0, 1] + R[1, 0]) / (4 * y), (R[1, 2] + R[2, 1]) / (4 * y)
    else:
        z = 0.5 * np.sqrt(max(1.0 - R[0, 0] - R[1, 1] + R[2, 2], 0.0))
        w, x, y = (R[1, 0] - R[0, 1]) / (4 * z), (R[0, 2] + R[2, 0]) / (4 * z), (R[1, 2] + R[2, 1]) / (4 * z)
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    w += 1.0
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    out = np.empty((3, 3))
    out[0, 0], out[0, 1], out[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    out[1, 0], out[1, 1], out[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    out[2, 0], out[2, 1], out[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return out


@njit(cache=True)
def lu_solve(A: Mat, b: Vec) -> Vec:
    """x = A^-1 b for a small square A: Gaussian elimination with partial pivoting, as compiled loops.

    The law solves two 6x6 systems a tick. numba's np.linalg.solve wraps LAPACK's dgesv in copies to
    Fortran order, a pivot array and scans for non-finite values, and that wrapper, compiled into every
    function that solves, cost 4-5 s of a first start (serve from an empty numba cache: ready after 35-36 s
    with it, 29-33 s with this loop, two runs each). In the tick the two cost the same, within the noise of
    eight paired ``bench`` runs, and every episode we compared came out bit-identical. A pivot that is
    exactly zero (a singular A) gives x = inf, which damped_pinv_solve's bound test sends to its SVD path,
    as LAPACK's error did. Non-finite entries give a non-finite x, which that test sends there too.
    """
    n = A.shape[0]
    LU = np.empty((n, n))
    x = np.empty(n)
    for i in range(n):
        x[i] = b[i]
        for j in range(n):
            LU[i, j] = A[i, j]
    for k in range(n):
        pivot, best = k, abs(LU[k, k])
        for i in range(k + 1, n):
            if abs(LU[i, k]) > best:
                pivot, best = i, abs(LU[i, k])
        if best == 0.0:
            return np.full(n, np.inf)
        if pivot != k:
            for j in range(n):
                LU[k, j], LU[pivot, j] = LU[pivot, j], LU[k, j]
            x[k], x[pivot] = x[pivot], x[k]
        for i in range(k + 1, n):
            f = LU[i, k] / LU[k, k]
            for j in range(k + 1, n):
                LU[i, j] -= f * LU[k, j]
            x[i] -= f * x[k]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for j in range(i + 1, n):
            acc -= LU[i, j] * x[j]
        x[i] = acc / LU[i, i]
    return x


@njit(cache=True)
def damped_pinv_solve(J: Mat, b: Vec, sigma_min: float = SIGMA_MIN) -> Vec:
    """x = J^+ b with damped least squares near singularities.

    The damping lambda^2 grows smoothly from 0 as the smallest singular value of J falls below
    ``sigma_min`` (Nakamura-Hanafusa / Chiaverini style), so away from singularities this is the exact
    Moore-Penrose pseudo-inverse (for a square J, the inverse). A square J is first tried with an LU
    solve (lu_solve, cheap); since |x| <= |b| / sigma_min(J), a result larger than |b| / sigma_min means J may be
    near-singular, and the SVD path decides.

    Args:
        J: (m, n) Jacobian.
        b: (m,) right-hand side.
        sigma_min: singular value [J units] below which damping starts.

    Returns:
        x (n,).
    """
    b = np.ascontiguousarray(b)  # np.linalg reads J in any layout (it copies it for LAPACK)
    if J.shape[0] == J.shape[1]:
        x = lu_solve(J, b)
        if sigma_min * sigma_min * dot(x, x) <= dot(b, b):  # NaN fails this test too
            return x
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    s_last = s[-1]
    lam2 = 0.0 if s_last >= sigma_min else (1.0 - (s_last / sigma_min) ** 2) * sigma_min**2
    return matTvec(Vt, (s / (s * s + lam2)) * matTvec(U, b))  # V diag(...) U^T b
