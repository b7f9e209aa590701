"""Compiled loops of the exact solver's pass over its kernel cache (numba).

The exact incremental solver reads its whole kernel cache once per episode, through products
``out = W @ B[:n, start:stop]`` of one or two coefficient rows W with a C-ordered block B
(:mod:`riskrl.agents._kernel_cache`). Those products are the memory-bound core of RA-UCB, so
they are compiled loops that read B exactly once: four rows of B at a time, each output
column accumulated in a fixed order::

    out[r, j] = (...((B[0, j] W[r, 0] + B[1, j] W[r, 1] + B[2, j] W[r, 2] + B[3, j] W[r, 3])
                     + (B[4, j] W[r, 4] + ... + B[7, j] W[r, 7])) + ...)

The inner loop runs along the columns (vectorised by LLVM without reassociation, so every
column's sum is the same whatever the column range: splitting the columns across threads
gives the same numbers bit for bit). Measured here (one thread, 16 blocks of 250 x 50,000 with
row stride 50,000, five rounds, medians): 17.2 GB/s for one row and 16.8 GB/s for two, against
16.6 GB/s for a numpy sum of the same bytes, 18.6 GB/s for a compiled vectorised sum of the
whole buffers, and about 14 / 12 GB/s for OpenBLAS's ``dgemv`` / accumulated ``dgemm`` panels
(:func:`riskrl.agents._blas.rows_product`, used here for three rows or more).

For the delta action kernel (one action per block) :func:`fold_action_values` runs an
action's whole share of the pass in one call: the product, then, over the columns while they
are in L2, the rank-one variance update, the exploration bonus where the variance changed and
the running maximum over actions, which took five to eight numpy passes and calls per block.

numba is imported, and the loops compiled (or loaded from numba's on-disk cache), at the first
call: importing riskrl does not import numba. That start costs about 1 s once per process, which
the loops save back only on large blocks (about 13 ms per GB read here), so the solver uses them
for blocks of at least :data:`COMPILED_MIN_ENTRIES` entries (:func:`use_compiled`) and
OpenBLAS below: a run of a few hundred episodes never imports numba.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from riskrl.agents._blas import rows_product

__all__ = ["block_rows_product", "fold_action_values", "use_compiled", "COMPILED_MIN_ENTRIES"]

COMPILED_MIN_ENTRIES = 1 << 21
"""Fewest entries (centers x kept next states) of a cache block for which the solver uses the
compiled loops (about 2 million: a block of the benchmark problem after about 400 episodes)."""


def use_compiled(n: int, R: int) -> bool:
    """Whether a block of ``n`` centers x ``R`` kept next states takes the compiled loops (the
    decision is the whole block's, so that every thread's column range takes the same path)."""
    return n * R >= COMPILED_MIN_ENTRIES


@lru_cache(maxsize=1)
def _compiled() -> tuple[Any, Any, Any]:
    """The compiled loops: one row, two rows, and one action's pass (numba; compiled at the
    first call, or loaded from numba's cache)."""
    import math

    from numba import njit

    jit = njit(nogil=True, boundscheck=False, cache=True)

    @jit
    def one_row(B, n, start, stop, a, out):  # pragma: no cover - compiled
        m = stop - start
        for j in range(m):
            out[j] = 0.0
        i = 0
        while i + 4 <= n:
            a0, a1, a2, a3 = a[i], a[i + 1], a[i + 2], a[i + 3]
            r0, r1 = B[i, start:stop], B[i + 1, start:stop]
            r2, r3 = B[i + 2, start:stop], B[i + 3, start:stop]
            for j in range(m):
                out[j] += a0 * r0[j] + a1 * r1[j] + a2 * r2[j] + a3 * r3[j]
            i += 4
        while i < n:
            a0, r0 = a[i], B[i, start:stop]
            for j in range(m):
                out[j] += a0 * r0[j]
            i += 1

    @jit
    def two_rows(B, n, start, stop, a, v, out0, out1):  # pragma: no cover - compiled
        m = stop - start
        for j in range(m):
            out0[j] = 0.0
            out1[j] = 0.0
        i = 0
        while i + 4 <= n:
            a0, a1, a2, a3 = a[i], a[i + 1], a[i + 2], a[i + 3]
            v0, v1, v2, v3 = v[i], v[i + 1], v[i + 2], v[i + 3]
            r0, r1 = B[i, start:stop], B[i + 1, start:stop]
            r2, r3 = B[i + 2, start:stop], B[i + 3, start:stop]
            for j in range(m):
                b0, b1, b2, b3 = r0[j], r1[j], r2[j], r3[j]
                out0[j] += a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3
                out1[j] += v0 * b0 + v1 * b1 + v2 * b2 + v3 * b3
            i += 4
        while i < n:
            a0, v0, r0 = a[i], v[i], B[i, start:stop]
            for j in range(m):
                b0 = r0[j]
                out0[j] += a0 * b0
                out1[j] += v0 * b0
            i += 1

    @jit
    def fold(B, n, start, stop, a, v, has_v, coef, n_old, lo, s2, bonus, beta, lam, V, first,
             out0, out1):  # pragma: no cover - compiled
        if has_v:
            two_rows(B, n, start, stop, a, v, out0, out1)
        else:
            one_row(B, n, start, stop, a, out0)
        for j in range(stop - start):
            if has_v and j < n_old:
                c = out1[j] * out1[j]
                s2[j] += c * coef
            if j >= lo:
                b = max(s2[j], 0.0) / lam
                bonus[j] = math.sqrt(b) * beta
            q = out0[j] + bonus[j]
            if first:
                V[j] = q
            else:
                V[j] = max(V[j], q)

    return one_row, two_rows, fold


def _check_block(block: np.ndarray, n: int, start: int, stop: int) -> None:
    if not (block.flags.c_contiguous and block.dtype == np.float64 and block.ndim == 2
            and n <= block.shape[0] and 0 <= start <= stop <= block.shape[1]):
        raise ValueError("block must be a C-contiguous float64 matrix holding rows [0, n) and "
                         f"columns [{start}, {stop}); got shape {block.shape}")


def block_rows_product(W: np.ndarray, block: np.ndarray, n: int, start: int, stop: int,
                       out: np.ndarray, compiled: bool = True) -> np.ndarray:
    """``out = W @ block[:n, start:stop]``, reading those entries of the block once.

    Parameters
    ----------
    W : ndarray of shape (k, n), C-contiguous float64
        The coefficient rows (k = 1 or 2 take the compiled loops; more rows take
        :func:`riskrl.agents._blas.rows_product`).
    block : ndarray of shape (>= n, >= stop), C-contiguous float64
        The whole cache block (its spare rows and columns are not read).
    n, start, stop : int
        Rows ``[0, n)`` and columns ``[start, stop)`` of the block.
    out : ndarray of shape (k, stop - start), float64, rows contiguous (overwritten)
    compiled : bool, default=True
        False: OpenBLAS's products (:func:`riskrl.agents._blas.rows_product`) for any k.

    Returns
    -------
    out
    """
    k = W.shape[0]
    if W.shape[1] != n or out.shape != (k, stop - start):
        raise ValueError(f"W {W.shape}, out {out.shape} do not match n={n} and columns "
                         f"[{start}, {stop})")
    _check_block(block, n, start, stop)
    if k > 2 or not compiled:
        return rows_product(W, block[:n, start:stop], out)
    one_row, two_rows, _ = _compiled()
    if k == 1:
        one_row(block, n, start, stop, W[0], out[0])
    elif k == 2:
        two_rows(block, n, start, stop, W[0], W[1], out[0], out[1])
    return out


def fold_action_values(W: np.ndarray, block: np.ndarray, n: int, start: int, stop: int,
                       coef: float, n_old: int, lo: int, s2: np.ndarray, bonus: np.ndarray,
                       beta: float, lam: float, V: np.ndarray, first: bool,
                       out: np.ndarray) -> None:
    """One action's whole share of the cached backward pass, over the columns [start, stop)
    (the delta action kernel: one action per block), in one compiled call.

    With ``mu = W[0] @ block[:n, start:stop]`` and, if W has a second row (the episode's new
    center), ``c = W[1] @ block[:n, start:stop]`` from the same pass, then per column j::

        s2[j]    += coef * c[j]^2                      (j < n_old: columns kept before)
        bonus[j]  = beta * sqrt(max(s2[j], 0) / lam)   (j >= lo: where s2 changed)
        V[j]      = mu[j] + bonus[j]                   (first action) or
                    max(V[j], mu[j] + bonus[j])        (the others)

    the same operations, in the same order, as the numpy passes of the general path, so the
    same numbers bit for bit. ``s2``, ``bonus`` and ``V`` are the columns' slices (length
    stop - start, contiguous; updated in place); ``out`` is a (k, stop - start) work array
    (the products, left in it).
    """
    k = W.shape[0]
    m = stop - start
    if k not in (1, 2) or W.shape[1] != n or out.shape[0] < k or out.shape[1] != m:
        raise ValueError(f"W {W.shape} and out {out.shape} do not match n={n} and columns "
                         f"[{start}, {stop}) (one or two rows)")
    _check_block(block, n, start, stop)
    if not (s2.shape == bonus.shape == V.shape == (m,)):
        raise ValueError(f"s2, bonus and V must have shape ({m},)")
    fold = _compiled()[2]
    fold(block, n, start, stop, W[0], W[k - 1], k == 2, float(coef), int(n_old), int(lo), s2,
         bonus, float(beta), float(lam), V, bool(first), out[0], out[k - 1])
