"""Entropic value-at-risk (EVaR), solved by a vectorised safeguarded Halley iteration.

``EVaR_alpha(Z) = sup_{z > 0} -(1/z) log(E[exp(-z Z)] / alpha)`` (SPEC §2). With
``u = Z - min Z >= 0`` (a shift that keeps every exponent <= 0: no overflow) and the tilted
law ``q_z ∝ p exp(-z u)``, the first-order condition of this concave problem in ``t = 1/z``
is ``KL(q_z || p) = log(1/alpha)``, and ``KL(q_z || p) = z L'(z) - L(z)`` rises
monotonically from 0 (z = 0) to ``-log P(Z = min Z)`` (z -> inf), ``L(z) = log E e^{-z u}``.
So the supremum is attained iff ``alpha > P(Z = min Z)``; otherwise EVaR is ``min Z``.

How it is computed (``_evar_block``): rows are solved in blocks, transposed (atoms along
axis 0, rows along axis 1) so that every per-row sum adds contiguous rows of the block (SIMD)
and the per-row scalar work of the iteration is vectorised over the block. Each row is
shifted and scaled, ``x = u / sigma`` (sigma is raised to ``max u / 2^16`` where it is
smaller: float32 would overflow); the root is sought in float32 (twice as fast as
float64) until the steps are a few percent; EVaR is then the objective there, corrected to
second order from one float64 pass (it is stationary at the root), and the envelope comes
from the float64 iteration, whose first step usually meets its stopping rule. Each
evaluation of the tilted moments is one pass of ``exp`` and three or four column sums, a
cache-sized chunk of the block at a time (``_tilted_sums``).
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np
from numpy.typing import NDArray

from riskrl._validation import Interval
from riskrl.risk._base import RiskMeasure, check_finite, float_param

__all__ = ["EVaR"]

_RTOL = 1e-12
"""Stop when |KL(q_z || p) - log(1/alpha)| <= _RTOL * log(1/alpha) ..."""
_STEP_RTOL = 1e-4
"""... or when a Halley step accepted inside the bracket moves z by at most this (relative):
the next error is then of order _STEP_RTOL**3."""
_MAX_ITER = 100
_COARSE_STEP_RTOL = 4e-2
"""The float32 iteration stops a row at a step of this size (relative): its error is then of
order _COARSE_STEP_RTOL**3, or the float32 rounding, well inside _STEP_RTOL."""
_COARSE_MAX_ITER = 8
"""Float32 steps at most (then the float64 iteration takes over from where they are)."""
_BLOCK = 2**19
"""Values per block of rows solved together (8192 rows of 64 atoms)."""
_CHUNK = 2**19
"""Bytes per array in a chunk of a block (2048 rows of 64 atoms in float32), the unit of the
passes over the atoms, so that their working arrays stay in cache."""
_LOG2E = 1.0 / math.log(2.0)
_P_TINY = 2.0**-900
"""Below this ``P(Z = min Z)`` (possible with weights only), the exponentials of the passes
are multiplied by a power of 2 (``_shift``): near the root, the tilted weights
``p exp(-z x)`` are of the order of ``P(Z = min Z)``, and would otherwise be flushed to 0
(below 2^-1000) or subnormal, with few significant bits."""
_X_CAP = 2.0**16
"""Largest scaled value ``x = u / sigma`` of a row (else it is scaled by ``max u / _X_CAP``
instead): where sigma is tiny next to the range (one atom off the minimum holds almost all
the mass), ``x`` and its powers in the moment sums would overflow float32 (``x^3`` beyond
about 7e12) or lose float64's range. Equally weighted rows reach ``max u / sigma ~ sqrt(n)``
at most, so the cap only acts on (extremely) skewed weights."""


def _evar_rows(
    v: NDArray, w: NDArray | None, alpha: float, want_q: bool, owner: str
) -> tuple[NDArray, NDArray | None]:
    """EVaR of each row of ``v`` (B, n) and, if ``want_q``, its envelope, block by block."""
    n_rows, n = v.shape
    value = np.empty(n_rows)
    q = np.empty(v.shape) if want_q else None
    a = math.log(1.0 / alpha)
    width = max(1, min(n_rows, _BLOCK // n))
    ws = _Workspace(n, width, weighted=w is not None)
    # overflow/NaN in trial steps is caught by the safeguards, not by warnings
    with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
        for i in range(0, n_rows, width):
            sl = slice(i, i + width)
            vb, wb = v[sl], None if w is None else w[sl]
            try:
                value[sl], Q = _evar_block(vb, wb, alpha, a, ws, want_q, owner, v)
            except _TinyRange as tiny:
                # EVaR(c Z) = c EVaR(Z) for c > 0, and the envelope does not change: rows of a
                # subnormal range are scaled by 2^600 (exactly), the others kept
                scale = np.where(tiny.rows, 2.0**600, 1.0)
                vs = vb if wb is None else np.where(wb > 0, vb, 0.0)  # (ignored atoms)
                value[sl], Q = _evar_block(vs * scale[:, None], wb, alpha, a, ws, want_q,
                                           owner, v)
                value[sl] /= scale
            bad = ~np.isfinite(value[sl])
            if want_q:
                q[sl] = Q.T
                bad |= ~np.isfinite(q[sl]).all(axis=-1)
            if bad.any():  # a range beyond float64's, or moments lost below it
                rows = np.flatnonzero(bad) + i
                value[rows], Q = _evar_rescaled(v[rows], None if w is None else w[rows],
                                                alpha, a, ws, want_q, owner, v)
                if want_q:
                    q[rows] = Q.T
    return value, q


def _evar_rescaled(vb: NDArray, wb: NDArray | None, alpha: float, a: float, ws: _Workspace,
                   want_q: bool, owner: str, v: NDArray) -> tuple[NDArray, NDArray | None]:
    """``_evar_block`` on rows scaled by the power of 2 of their largest |value| (exact:
    EVaR(c Z) = c EVaR(Z) for c > 0, and the envelope does not change), so that they are of
    order 1: for ranges beyond float64's (max Z - min Z overflows) or near its bottom."""
    vs = vb if wb is None else np.where(wb > 0, vb, 0.0)  # (ignored atoms)
    _, e = np.frexp(np.max(np.abs(vs), axis=-1))
    value, Q = _evar_block(np.ldexp(vs, -e[:, None]), wb, alpha, a, ws, want_q, owner, v)
    return np.ldexp(value, e), Q


class _TinyRange(Exception):
    """Raised by ``_shift_and_scale`` for rows whose range is of subnormal size."""

    def __init__(self, rows: NDArray) -> None:
        super().__init__("rows of subnormal range")
        self.rows = rows


class _Workspace:
    """Buffers reused from block to block: the block transposed (``u / sigma`` in float64
    and float32, the weights) and the buffers of one chunk."""

    def __init__(self, n: int, width: int, weighted: bool) -> None:
        self.u = np.empty((n, width))
        self.x = np.empty((n, width), np.float32)
        self.w = np.empty((n, width)) if weighted else None
        self.w32 = np.empty((n, width), np.float32) if weighted else None
        self.e64 = np.empty((n, min(width, max(1, _CHUNK // (8 * n)))))
        self.e32 = np.empty((n, min(width, max(1, _CHUNK // (4 * n)))), np.float32)
        self.t = np.empty(self.e32.shape)  # float64, of the width of the float32 chunks


def _chunks(k: int, width: int) -> list[slice]:
    return [slice(c, min(c + width, k)) for c in range(0, k, width)]


def _evar_block(vb: NDArray, wb: NDArray | None, alpha: float, a: float, ws: _Workspace,
                want_q: bool, owner: str, v: NDArray) -> tuple[NDArray, NDArray | None]:
    """EVaR (and envelope, transposed) of the rows of one block ``vb`` (k, n)."""
    k = vb.shape[0]
    U, X = ws.u[:, :k], ws.x[:, :k]
    W = W32 = None
    if wb is not None:
        W, W32 = ws.w[:, :k], ws.w32[:, :k]
    m, top, p_min, mean, inv_sigma, x_top = _shift_and_scale(vb, wb, U, X, W, W32, ws.t,
                                                             owner, v)
    # P(Z = min Z) >= alpha: EVaR = min Z. Also where p_min is alpha up to its rounding (a count
    # times 1/n, or renormalised weights, one ulp below alpha): there -log(p_min) <= log(1/alpha)
    # leaves no tilt with KL = log(1/alpha) below the bound K = -log(p_min) (the solver's root).
    degenerate = (alpha <= p_min) | (a >= -np.log(p_min))
    shift = None if W is None else _shift(p_min)  # (equal weights: p_min >= 1 / n)
    z = np.zeros(k)
    mu = mean if alpha == 1.0 else np.zeros(k)
    live = np.flatnonzero(~degenerate)
    if alpha < 1.0 and live.size:
        if live.size == k:  # no degenerate row: views instead of copies
            live = slice(None)
        x_max = float(x_top.max())  # bounds z x in the passes of exp
        z[live], mu[live] = _solve(
            U[:, live], None if W is None else W[:, live], X[:, live],
            None if W is None else W32[:, live], p_min[live], x_top[live], a, x_max, ws,
            want_q, None if shift is None else shift[live])
        mu[live] /= inv_sigma[live]
    Q = _tilted(U, W, z, degenerate, shift) if want_q else None
    value = m + mu  # min Z <= EVaR <= E Z <= max Z, up to rounding:
    np.maximum(value, m, out=value)
    if top is not None:  # (equal weights: E Z is below max Z by (max Z - min Z) / n)
        np.minimum(value, top, out=value)
    return value, Q


def _shift_and_scale(vb: NDArray, wb: NDArray | None, U: NDArray, X: NDArray,
                     W: NDArray | None, W32: NDArray | None, T: NDArray, owner: str,
                     v: NDArray
                     ) -> tuple[NDArray, NDArray | None, NDArray, NDArray, NDArray, NDArray]:
    """Fill ``U`` with ``u / sigma`` (transposed; zero-weight atoms set to 0), ``X`` with
    its float32 copy and ``W``, ``W32`` with the weights, a chunk of the width of the
    buffer ``T`` at a time (in cache). Where ``max u / sigma > _X_CAP``, sigma is replaced
    by ``max u / _X_CAP``.

    Returns ``m = min Z``, ``max Z`` (with weights; else None), ``p_min = P(Z = m)``,
    ``E u``, ``1 / sigma`` and ``max u / sigma`` per row (over the atoms of positive
    weight; for equal weights, the largest of the block, a bound). A NaN or infinity in
    ``vb`` raises the error of ``check_finite(v)``.
    """
    k, n = vb.shape
    scale = 1.0 / n if W is None else 1.0
    m, p_min, r1, r2 = (np.empty(k) for _ in range(4))
    top = None if W is None else np.empty(k)
    inv_sigma = np.empty(k)
    for c in _chunks(k, T.shape[1]):
        u, x = U[:, c], X[:, c]
        np.copyto(u, vb[c].T)
        if W is None:
            m[c] = np.minimum.reduce(u, axis=0)
            u -= m[c]
            zero = u == 0
            if n < 256:  # count the minimal atoms in bytes: 4x faster than in intp
                p_min[c] = np.add.reduce(zero.view(np.uint8), axis=0, dtype=np.uint8)
            else:
                p_min[c] = np.add.reduce(zero, axis=0, dtype=np.intp)
            r1[c] = _colsum(u)
            if not np.isfinite(r1[c]).all():  # NaN or inf (or overflow in u)
                check_finite(v, owner)
            r2[c] = _coldot(u, u)
        else:  # zero-weight atoms are ignored: u = 0 there, with weight 0
            p = W[:, c]
            np.copyto(p, wb[c].T)
            np.copyto(W32[:, c], p)
            masked = T[:, : u.shape[1]]  # u with the zero-weight atoms at +inf
            np.copyto(masked, u)
            np.copyto(masked, np.inf, where=p <= 0)
            m[c] = np.minimum.reduce(masked, axis=0)
            top[c] = np.maximum.reduce(u, axis=0, where=p > 0, initial=-np.inf)
            u -= m[c]
            if not np.isfinite(_colsum(u)).all():  # also under zero weights: an error too
                check_finite(v, owner)
            np.copyto(u, 0.0, where=p <= 0)
            p_min[c] = np.add.reduce(p, axis=0, where=u == 0)
            r1[c] = _coldot(p, u)
            r2[c] = _coldot3(p, u, u)
        r1[c] *= scale
        r2[c] *= scale  # the variance of u, bounded below (and refined below if so):
        sig = inv_sigma[c] = _inv_sqrt(np.maximum(r2[c] - r1[c] ** 2, 1e-6 * r2[c]))
        u *= sig  # the moments below are of order 1 whatever the scale of v
        np.copyto(x, u)
    if W is None:
        p_min /= n  # (a count: exactly rounded, unlike count * (1 / n))
    bad = ~(r2 - r1 * r1 > 1e-6 * r2)  # cancellation, or u^2 out of range: sigma anew
    if bad.any():
        d = U[:, bad]
        d_max = np.max(d, axis=0)
        t = 1.0 / d_max  # first bring u to [0, 1]
        tiny = (d_max > 0) & ~(t < np.inf)  # a range of subnormal size: 1 / sigma overflows
        if tiny.any():
            rows = np.zeros(k, dtype=bool)
            rows[np.flatnonzero(bad)[tiny]] = True
            raise _TinyRange(rows)
        np.copyto(t, 1.0, where=~(t < np.inf))
        d *= t
        d -= _colsum(d) * scale if W is None else _coldot(d, W[:, bad])
        d *= d
        t *= _inv_sqrt(_colsum(d) * scale if W is None else _coldot(d, W[:, bad]))
        inv_sigma[bad] *= t
        U[:, bad] *= t
        X[:, bad] = U[:, bad]
    if W is None and 4 * (n - 1) <= _X_CAP**2:  # max u / sigma <= 2 sqrt(n - 1) (Samuelson)
        return m, None, p_min, r1, inv_sigma, np.full(k, float(X.max()))
    x_top = np.maximum.reduce(X, axis=0).astype(np.float64)  # max u / sigma
    wide = x_top > _X_CAP  # (inf where float32 overflowed)
    if wide.any():
        t = _X_CAP / np.max(U[:, wide], axis=0)
        inv_sigma[wide] *= t
        U[:, wide] *= t
        X[:, wide] = U[:, wide]
        x_top[wide] = _X_CAP
    return m, top, p_min, r1, inv_sigma, x_top


def _shift(p_min: NDArray) -> NDArray | None:
    """Per row, the power of 2 by which ``exp(-z x)`` is multiplied in the passes (so that
    ``P(Z = min Z) e`` is about 2^-200 at least: no flushed or subnormal terms near the
    root, and no overflow of ``e x^3``), or None if no row needs one (``_P_TINY``)."""
    tiny = p_min < _P_TINY
    if not tiny.any():
        return None
    return np.where(tiny, np.floor(-np.log2(p_min)) - 200.0, 0.0)


def _tilted(U: NDArray, W: NDArray | None, z: NDArray, degenerate: NDArray,
            shift: NDArray | None) -> NDArray:
    """``q ∝ p exp(-z u)`` (transposed); ``p`` restricted to the minimal atoms where
    degenerate."""
    Q = np.multiply(U, -z)
    if shift is not None:
        Q += shift * math.log(2.0)
    np.exp(Q, out=Q)
    if W is not None:
        Q *= W
    if degenerate.any():
        Q[:, degenerate] = np.where(U[:, degenerate] == 0, 1.0, 0.0) * (
            1.0 if W is None else W[:, degenerate])
    Q /= _colsum(Q)
    return Q


def _solve(U: NDArray, W: NDArray | None, X: NDArray, W32: NDArray | None, p_min: NDArray,
           x_top: NDArray, a: float, x_max: float, ws: _Workspace, want_q: bool,
           shift: NDArray | None) -> tuple[NDArray, NDArray]:
    """The tilt x* > 0 with ``KL(q_x || p) = a`` and EVaR (in units of sigma, of u), per
    column of ``U`` (``x = u / sigma``, sigma the standard deviation of u, atoms along
    axis 0, zero-weight atoms set to 0; ``W`` the weights, None for equal ones).

    Columns must be non-degenerate: ``a < -log p_min``. ``X`` and ``W32`` are float32
    copies of ``U`` and ``W``, ``x_top`` the largest ``x`` per column (or a bound) and
    ``x <= x_max``; ``shift`` is that of ``_shift``. The start is exact for a Gaussian in
    ``Y = -log(1 - KL / K)``, ``K = -log p_min``: ``Y ~ x^2 / (2K)`` near 0, so
    ``x0 = sqrt(2 K Y*)``. The iteration runs in float32 until its steps are below
    ``_COARSE_STEP_RTOL``. For the envelope (``want_q``), it goes on in float64, usually
    for one more evaluation, and EVaR is the tilted mean ``E_{q_x*}[x]``; otherwise EVaR
    is the objective itself at the float32 root (``_objective``).
    """
    scale = 1.0 / U.shape[0] if W is None else 1.0
    K = -np.log(p_min)
    x0 = np.sqrt(-2.0 * K * np.log1p(-a / K))
    x = _iterate(X, W32, scale, p_min, a, x0, x_max, ws.e32, step_rtol=_COARSE_STEP_RTOL,
                 rtol=1e-6, max_iter=_COARSE_MAX_ITER, want_mu=False, strict=False)[0]
    np.copyto(x, x0, where=~np.isfinite(x))  # (defensive: the float32 pass keeps x finite)
    if want_q:
        return _iterate(U, W, scale, p_min, a, x, x_max, ws.e64, shift=shift)
    value, ok = _objective(U, W, scale, a, x, x_top, x_max, ws.e64, shift)
    bad = np.flatnonzero(~ok)
    if bad.size:  # not close enough to the root: the float64 iteration
        x[bad], value[bad] = _iterate(U[:, bad], None if W is None else W[:, bad], scale,
                                      p_min[bad], a, x[bad], x_max, ws.e64,
                                      shift=None if shift is None else shift[bad])
    return x, value


def _objective(U: NDArray, W: NDArray | None, scale: float, a: float, x: NDArray,
               x_top: NDArray, x_max: float, E: NDArray, shift: NDArray | None
               ) -> tuple[NDArray, NDArray]:
    """EVaR (of u, in units of sigma) from the objective ``V(x) = -(L(x) + a) / x`` near its
    maximiser x*, ``L(x) = log E exp(-x u)``, with a mask of the columns where it is exact.

    V is stationary at x*, so with ``d = x* - x`` (a Newton step on ``KL(x) = a``,
    ``KL' = x var``): ``V(x*) = V(x) + var d^2 / (2x) + O(d^3)`` (as ``V' = (a - KL) / x^2``
    and ``V'' = -var / x`` there). That takes one pass and three column sums in float64,
    where the tilted mean ``E_{q_x*}[x] = V(x*)`` would take four and a converged x*, its
    error being first order in x* - x. The remainder is at most
    ``var |d|^3 (3 + x R) / (6 x^2)`` (``KL'' = var - x k3`` and ``|k3| <= R var``, R the
    largest x or a bound, ``x_top``): the value is used where that is below ``_RTOL R`` and
    ``|d| <= _STEP_RTOL x`` (for a near-Gaussian row, the remainder is then of order
    _STEP_RTOL**3; where one atom off the minimum holds almost all the mass, x R is large
    and the float32 root is often not close enough) and where x > 1e-3 (the cancellation
    in ``L + a`` costs a relative 1e-16 / x).
    """
    S0, S1, S2 = _tilted_sums(U, W, x, x_max, E, third=False, shift=shift)[:3]
    mu = S1 / S0
    var = S2 / S0 - mu * mu
    L = np.log(S0) + math.log(scale)
    if shift is not None:
        L -= shift * math.log(2.0)
    d = (a + x * mu + L) / (x * var)  # (a - KL) / KL', KL = -x mu - L
    value = -(L + a) / x + var * d * d / (2.0 * x)
    ad = np.abs(d)
    ok = (ad <= _STEP_RTOL * x) & (x > 1e-3) & np.isfinite(value)
    xr = x * x_top
    remainder = ad * ad
    remainder *= ad
    remainder *= var
    remainder *= xr + 3.0  # 6 x^2 times the bound
    ok &= remainder <= (6.0 * _RTOL) * x * xr
    return value, ok


def _tilted_sums(X: NDArray, W: NDArray | None, z: NDArray, x_max: float, E: NDArray,
                 third: bool = True, shift: NDArray | None = None) -> NDArray:
    """Rows ``(S0, S1, S2, S3)``: the column sums of ``p e x^j``, ``e = exp(-z x)``
    (``W = None``: ``p = 1``), in float64, computed a chunk at a time in the dtype of ``X``
    (``E`` is the pass buffer); ``S3`` is left out (uninitialised) unless ``third``. With
    ``shift`` (float64 only), ``e = 2^shift exp(-z x)``.

    Where ``z x_max`` is large enough, ``e`` below 2^-100 (float32) or 2^-1000 (float64)
    is set to 0: subnormal numbers would slow the pass down tenfold, and the change to the
    sums (``S0 >= P(Z = min Z)``) is far below their rounding. (A floor instead of 0 would
    make KL flat at large z, where the iteration could stop.)
    """
    k = X.shape[1]
    S = np.empty((4, k))
    nz = (z * -_LOG2E).astype(X.dtype)  # exp(-z x) = exp2(x * nz); exp2 is faster
    floor = -100.0 if X.dtype == np.float32 else -1000.0
    flush = shift is not None or (k > 0 and nz.min() * x_max < floor)
    for c in _chunks(k, E.shape[1]):
        x = X[:, c]
        e = np.multiply(x, nz[c], out=E[:, : x.shape[1]])
        if shift is not None:
            e += shift[c]
        if flush:
            np.copyto(e, -np.inf, where=e < floor)
        np.exp2(e, out=e)
        if W is not None:
            e *= W[:, c]
        S[0, c] = _colsum(e)
        S[1, c] = _coldot(e, x)
        S[2, c] = _coldot3(e, x, x)
        if third:
            e *= x
            S[3, c] = _coldot3(e, x, x)
    return S


def _halley_step(S: NDArray, z: NDArray, c: NDArray, log_pmin: NDArray, want_bend: bool
                 ) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray, NDArray | None]:
    """The Halley step on ``Y(z) - Y* = c - log(K - KL)`` from the sums ``S`` of
    ``_tilted_sums`` at ``z`` (overwritten), with the tilted mean, variance and third
    cumulant, ``K - KL`` and, if ``want_bend``, ``|Y'' / Y'|``, computed in place where it is
    cheap (a temporary of a block's length costs as much as an operation)."""
    S[1:] /= S[0]
    S0, mu, m2, m3 = S  # S0 and the tilted moments E_q x^j
    var = mu * mu
    k3 = m2 * -3.0
    k3 += var
    k3 += var
    k3 *= mu
    k3 += m3  # E_q (x - mu)^3 = m3 - 3 mu m2 + 2 mu^3
    np.subtract(m2, var, out=var)
    np.maximum(var, 0.0, out=var)
    gap = np.log(S0)  # K - KL = log S0 - log p_min + z mu, without cancellation
    gap -= log_pmin
    gap += np.multiply(z, mu, out=m2)
    np.maximum(gap, 1e-300, out=gap)
    f = np.log(gap, out=m3)
    np.subtract(c, f, out=f)  # Y - Y*
    ig = np.divide(1.0, gap, out=S0)
    d1 = z * var  # dY / dz
    d1 *= ig
    d2 = z * k3  # d2Y / dz2
    np.subtract(var, d2, out=d2)
    d2 *= ig
    d1sq = np.multiply(d1, d1, out=ig)
    d2 += d1sq
    bend = np.abs(d2 / d1) if want_bend else None
    d2 *= f
    den = np.multiply(d1sq, 2.0, out=d1sq)
    den -= d2
    step = np.multiply(f, d1, out=d2)
    step *= -2.0
    step /= den  # -2 f Y' / (2 Y'^2 - f Y'')
    return step, mu, var, k3, gap, bend


def _iterate(U: NDArray, W: NDArray | None, scale: float, p_min: NDArray, a: float,
             z: NDArray, x_max: float, E: NDArray, step_rtol: float = _STEP_RTOL,
             rtol: float = _RTOL, max_iter: int = _MAX_ITER, want_mu: bool = True,
             strict: bool = True, shift: NDArray | None = None) -> tuple[NDArray, NDArray]:
    """Safeguarded Halley iteration from ``z`` on the columns of ``U`` (float32 or float64).

    The root is sought for ``Y(z) = -log(1 - KL(z) / K) = Y*``, ``K = -log p_min`` the
    supremum of KL: Y grows like z^2 sigma^2 / (2K) for small z and like z * gap for large
    z, which keeps the steps well scaled both near the Gaussian regime and near the
    degenerate one (``alpha`` just above ``p_min``). Its derivatives come from the tilted
    cumulants: ``KL' = z k2``, ``KL'' = k2 - z k3`` (``d k_j / dz = -k_{j+1}``). A bracket
    on z replaces any step that leaves it by bisection in log z (or by a factor 4 while the
    upper side is open), and, if ``strict``, so does any step that does not halve the move
    of z before the last one (the rule of Numerical Recipes' ``rtsafe``: far from the root,
    where the tilted law is numerically all on the minimum or all off it, Y' and Y'' are
    rounding noise and the steps could crawl). A column stops when a step accepted inside
    the bracket is below ``step_rtol * z`` and, if ``strict``, below ``step_rtol`` times
    the length ``|Y' / Y''|`` over which Y is nearly linear (``~ z`` for a near-Gaussian
    row, ``~ z / K`` where one atom off the minimum holds almost all the mass), so that the
    next error is of order ``step_rtol**3`` of that length (the step is then taken, and mu
    moved by its Taylor expansion), or, after a step that left the bracket, when
    ``|KL - a| <= rtol * a`` or the bracket has collapsed. Converged columns are dropped
    once they are half of them. Returns ``z`` and the tilted mean ``mu`` per column
    (uninitialised unless ``want_mu``). ``shift``: see ``_tilted_sums`` (float64 only).
    """
    K = -np.log(p_min)
    gap_star = K - a  # the root has K - KL = gap_star
    c = np.log(K) + np.log1p(-a / K)  # Y(z) - Y* = c - log(K - KL)
    log_pmin = np.log(p_min) - math.log(scale)  # the sums are not scaled
    if shift is not None:  # but multiplied by 2^shift
        log_pmin += shift * math.log(2.0)
    lo = np.zeros(z.shape)
    hi = np.full(z.shape, np.inf)
    moves = np.full((2, z.size), np.inf)  # |change of z| at the last two iterations
    z_old = z
    out = np.empty((2, z.size))  # z, mu
    idx = None  # output index of each column, once converged columns have been dropped
    active = None  # mask of the columns still iterating; None: all of them
    for it in range(max_iter):
        if strict and it > 0:
            moves[1] = moves[0]
            np.abs(z - z_old, out=moves[0])
        S = _tilted_sums(U, W, z, x_max, E, shift=shift)
        step, mu, var, k3, gap, bend = _halley_step(S, z, c, log_pmin, strict)
        below = gap > gap_star  # KL < a
        np.copyto(lo, z, where=below)
        np.copyto(hi, z, where=~below)
        z_new = z + step
        ok = (z_new > lo) & (z_new < hi)  # NaN fails
        size = np.abs(step)
        if strict and it > 1:  # a step must halve the move before last (rtsafe's rule)
            ok &= size <= 0.5 * moves[1]
        small = ok & (size <= step_rtol * z)  # relative to z and to the length |Y' / Y''|
        if strict:
            small &= size * bend <= step_rtol
        done = small
        if not ok.all():
            b = np.flatnonzero(~ok)
            done = small.copy()
            lob, hib = lo[b], hi[b]
            done[b] = (np.abs(gap[b] - gap_star[b]) <= rtol * a) | (hib - lob <= 1e-15 * z[b])
            # bisection in log z once bracketed (lo = 0: halve), else a factor 4 outwards
            mid = np.where(lob > 0, np.sqrt(lob * hib), 0.5 * hib)
            z_new[b] = np.where(np.isfinite(hib), mid, 4.0 * z[b])
        if it == max_iter - 1:
            done = np.ones(z.shape, dtype=bool)
        if active is not None:
            done = done & active
        if done.any():
            # the accepted final step moves mu by its Taylor expansion (d mu / dz = -var)
            not_small = ~small
            s = step
            np.copyto(s, 0.0, where=not_small)  # (step may be NaN there)
            if want_mu:
                k3 *= 0.5 * s
                np.subtract(var, k3, out=var)
                var *= s
                np.copyto(var, 0.0, where=not_small)  # (k3 may be NaN there)
                np.subtract(mu, var, out=mu)
            for row, x in zip(out, (np.add(z, s, out=s), mu) if want_mu else (z + s,)):
                if idx is None:  # the columns are still those of the output
                    np.copyto(row, x, where=done)
                else:
                    row[idx[done]] = x[done]
            active = ~done if active is None else active & ~done
            n_active = np.count_nonzero(active)
            if n_active == 0:
                break
            if n_active <= 0.5 * active.size:  # drop the converged columns
                keep = np.flatnonzero(active)
                idx = keep if idx is None else idx[keep]
                z_new, z, lo, hi, c, gap_star, log_pmin = (
                    x[keep] for x in (z_new, z, lo, hi, c, gap_star, log_pmin))
                moves = moves[:, keep]
                shift = None if shift is None else shift[keep]
                U = U[:, keep]
                W = None if W is None else W[:, keep]
                active = None
        z_old, z = z, z_new
    return out[0], out[1]


def _inv_sqrt(var: NDArray) -> NDArray:
    """``1 / sqrt(var)``, or 1 (no scaling) where var is 0 or overflowed."""
    s = 1.0 / np.sqrt(var)
    np.copyto(s, 1.0, where=~(s < np.inf) | (s == 0.0))
    return s


def _colsum(x: NDArray) -> NDArray:
    return np.add.reduce(x, axis=0)


def _coldot(x: NDArray, y: NDArray) -> NDArray:
    return np.einsum("ji,ji->i", x, y)


def _coldot3(x: NDArray, y: NDArray, z: NDArray) -> NDArray:
    return np.einsum("ji,ji,ji->i", x, y, z)  # one pass (einsum has a 3-operand loop)


class EVaR(RiskMeasure):
    """Entropic value-at-risk of level ``alpha`` (coherent; Ahmadi-Javid 2012).

    ``EVaR_alpha(Z) = sup_{z > 0} -(1/z) log(E[exp(-z Z)] / alpha)``, the tightest lower
    bound on CVaR from the Chernoff inequality: ``EVaR_alpha <= CVaR_alpha <= E Z``.
    ``EVaR(1)`` is the mean; when ``alpha <= P(Z = min Z)`` the supremum is not attained and
    the value is ``min Z``. For ``Z ~ N(mu, sigma^2)``, ``EVaR = mu - sigma sqrt(-2 ln alpha)``.
    String form ``"evar:ALPHA"``.

    Parameters
    ----------
    alpha : float in (0, 1]
        Lower-tail level (smaller is more risk averse).

    Notes
    -----
    Dual representation: ``EVaR_alpha(Z) = min {E_q[Z] : KL(q || p) <= log(1/alpha)}``; the
    minimiser (the envelope) is the exponential tilting ``q ∝ p exp(-z* Z)`` at the optimal
    ``z*``, or ``p`` restricted to the minimal atoms in the degenerate case. ``z*`` solves
    ``KL(q_z || p) = log(1/alpha)`` by a safeguarded Halley iteration vectorised over the
    batch (see ``_iterate``): typically two or three evaluations of the tilted moments per
    row in float32, then one in float64. The value is the objective at that root, corrected
    to second order (``_objective``); ``envelope`` iterates on to about 1e-12 (relative) in
    z*, and ``sum(q * v) = E_{q*}[Z]`` equals the value to about 1e-12 (relative to the
    spread of Z). Measured exceptions: where the weight of the lowest atom is below about
    1e-20 and alpha near it, the value can exceed the exact one by up to 2e-11 (weights
    1e-100 to 1e-20), 1e-9 (to 1e-200) and 1e-8 (to 1e-300) of the spread.

    References
    ----------
    A. Ahmadi-Javid, "Entropic value-at-risk: A new coherent risk measure", Journal of
    Optimization Theory and Applications 155(3), 2012 (Def. 3.1, Eq. 12; Thm. 3.3, the dual
    representation). SPEC §2.
    """

    _parameter_constraints = {"alpha": [Interval(Real, 0, 1, closed="right")]}
    _spec_name = "evar"

    def __init__(self, alpha: float) -> None:
        self.alpha = float_param(alpha)
        self._validate()

    def _rows(self, v: NDArray, w: NDArray | None, owner: str, want_q: bool):
        n = v.shape[-1]
        return _evar_rows(v.reshape(-1, n), None if w is None else w.reshape(-1, n),
                          self.alpha, want_q, owner)

    def _value(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        return self._rows(v, w, owner, want_q=False)[0].reshape(v.shape[:-1])

    def _envelope(self, v: NDArray, w: NDArray | None, owner: str) -> NDArray:
        return self._rows(v, w, owner, want_q=True)[1].reshape(v.shape)
