"""Kernels of the kernel learners (RA-UCB, KOVI) and the memory-bound streaming product.

A learner regresses on ``z = (x, a)`` with the product kernel::

    k((x, a), (x', a')) = k_X(x, x') * K_A[a, a']

where ``k_X`` is a stationary state kernel with ``k_X(x, x) = 1`` ("rbf", "matern", "onehot")
and ``K_A`` an (A, A) positive semi-definite action kernel matrix; ``"delta"`` is the identity
(Kronecker delta), which makes the Gram matrix block-diagonal per action.

Formulas, for ``r = ||(x - x') / length_scale||`` (``length_scale`` a float or one float per
state dimension)::

    rbf:           exp(-r^2 / 2)
    matern nu=0.5: exp(-r)
    matern nu=1.5: (1 + sqrt(3) r) exp(-sqrt(3) r)
    matern nu=2.5: (1 + sqrt(5) r + 5 r^2 / 3) exp(-sqrt(5) r)
    onehot:        1 if x == x' (every coordinate) else 0   (tabular: one feature per state)

The RBF kernel is evaluated as ``exp([a, -|a|^2/2, 1] . [b, 1, -|b|^2/2])`` on inputs centred on
the second argument's mean: one matrix product and one exp pass (1.6 ns per entry here
against 4.5 ns for per-coordinate differences), with a cancellation error of about
1e-15 |a|^2 in the exponent.

References
----------
Rasmussen & Williams. Gaussian Processes for Machine Learning. MIT Press 2006, §4.2
(Eq. 4.14 and 4.17, the Matérn class).
Lam, Verma, Low, Jaillet. Risk-Aware RL with Coherent Risk Measures and Non-Linear Function
Approximation. ICLR 2023 (the RKHS of z = (x, a)).
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from riskrl.errors import InvalidParameterError

__all__ = ["StateKernel", "action_kernel_matrix", "stream_matmul", "tile_rows", "blas_threads"]

_SQRT3 = np.sqrt(3.0)
_SQRT5 = np.sqrt(5.0)


def work_array(holder: Any, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A float64 work array of ``shape`` kept as attribute ``name`` of ``holder`` (an object,
    or a ``threading.local`` for per-thread arrays), grown by doubling and reused across calls:
    fresh large arrays cost page faults at every call. Its contents are arbitrary."""
    size = math.prod(shape)  # (np.prod costs microseconds: this is called per block)
    buf = getattr(holder, name, None)
    if buf is None or buf.size < size:
        buf = np.empty(max(size, 2 * (0 if buf is None else buf.size)))
        setattr(holder, name, buf)
    return buf[:size].reshape(shape)


class StateKernel:
    """A stationary state kernel with unit diagonal, evaluated block-wise.

    Parameters
    ----------
    name : {"rbf", "matern", "onehot"}
    length_scale : float or ndarray of shape (d,)
        Ignored by "onehot".
    nu : {0.5, 1.5, 2.5}
        Smoothness of the Matérn kernel.
    """

    def __init__(self, name: str, length_scale: float | np.ndarray = 1.0, nu: float = 2.5):
        if name not in ("rbf", "matern", "onehot") or (name == "matern"
                                                       and nu not in (0.5, 1.5, 2.5)):
            raise InvalidParameterError(  # (the agents validate first: this is a safety net)
                f"StateKernel: unknown kernel {name!r} (nu={nu!r}); use 'rbf', 'onehot' or "
                "'matern' with nu in {0.5, 1.5, 2.5}.")
        self.name = name
        self.length_scale = np.asarray(length_scale, dtype=np.float64)
        self.nu = float(nu)
        self._local = threading.local()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_local", None)  # per-thread scratch: not copied
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._local = threading.local()

    def _scratch(self, shape: tuple[int, int]) -> np.ndarray:
        """A reused work array of the calling thread."""
        return work_array(self._local, "buf", shape)

    def _augment(self, X: np.ndarray, c: np.ndarray, side: str) -> np.ndarray:
        """``[X - c; -|X - c|^2 / 2; 1]`` (side "a") or ``[X - c; 1; -|X - c|^2 / 2]`` (side
        "b"), feature-major (d + 2, n), in a reused work array of the calling thread."""
        n, d = X.shape
        T = work_array(self._local, "aug_" + side, (d + 2, n))
        np.subtract(X.T, c[:, None], out=T[:d])
        sq, one = (T[d], T[d + 1]) if side == "a" else (T[d + 1], T[d])
        np.multiply(T[0], T[0], out=sq)
        for j in range(1, d):  # (the row of ones is the temporary: no fresh pages)
            np.multiply(T[j], T[j], out=one)
            sq += one
        sq *= -0.5
        one.fill(1.0)
        return T

    def scale(self, X: np.ndarray) -> np.ndarray:
        """Inputs divided by the length scale (identity for "onehot"), float64 (n, d)."""
        X = np.asarray(X, dtype=np.float64)
        if self.name == "onehot":
            return X
        if self.length_scale.ndim == 1 and self.length_scale.shape[0] != X.shape[1]:
            raise InvalidParameterError(
                f"The 'length_scale' parameter has {self.length_scale.shape[0]} entries but the "
                f"observations have {X.shape[1]} dimensions; pass a float or one per dimension."
            )
        return X / self.length_scale

    def __call__(self, A: np.ndarray, B: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Kernel matrix ``k(A_i, B_j)`` of *scaled* inputs A (n, d) and B (p, d)."""
        n, p = A.shape[0], B.shape[0]
        if out is None:
            out = np.empty((n, p))
        if self.name == "onehot":
            np.equal(A[:, None, 0], B[None, :, 0], out=out, casting="unsafe")
            for j in range(1, A.shape[1]):
                out *= A[:, None, j] == B[None, :, j]
            return out
        if self.name == "rbf":
            # exp([a, -|a|^2/2, 1] . [b, 1, -|b|^2/2]) = exp(-|a - b|^2 / 2): one product and
            # one exp pass; centred on B's mean so that the cancellation error stays ~1e-15.
            # The augmented inputs are built feature-major (d + 2, n), so that every pass runs
            # along the long axis (row-major (n, 2) arithmetic costs a loop per row in numpy).
            c = B.mean(axis=0) if len(B) else np.zeros(A.shape[1])
            Aa = self._augment(A, c, "a")
            Ba = self._augment(B, c, "b")
            np.matmul(Aa.T, Ba, out=out)
            return np.exp(out, out=out)
        _sqdist(A, B, out, self._scratch(out.shape) if A.shape[1] > 1 else None)
        np.sqrt(out, out=out)
        if self.nu == 0.5:
            out *= -1.0
            return np.exp(out, out=out)
        c = _SQRT3 if self.nu == 1.5 else _SQRT5
        out *= c  # out = c r
        e = self._scratch(out.shape)
        np.negative(out, out=e)
        np.exp(e, out=e)
        if self.nu == 1.5:
            out += 1.0
        else:  # 1 + c r + (c r)^2 / 3 == 1 + sqrt5 r + 5 r^2 / 3
            out += out * out / 3.0 + 1.0
        out *= e
        return out


def _sqdist(A: np.ndarray, B: np.ndarray, out: np.ndarray, tmp: np.ndarray | None) -> None:
    """Squared Euclidean distances into ``out``; exact per coordinate for small d."""
    d = A.shape[1]
    if d <= 8:
        np.subtract(A[:, None, 0], B[None, :, 0], out=out)
        out *= out
        if d > 1:
            for j in range(1, d):
                np.subtract(A[:, None, j], B[None, :, j], out=tmp)
                tmp *= tmp
                out += tmp
        return
    np.matmul(A, B.T, out=out)
    out *= -2.0
    out += np.einsum("ij,ij->i", A, A)[:, None]
    out += np.einsum("ij,ij->i", B, B)[None, :]
    np.maximum(out, 0.0, out=out)


def action_kernel_matrix(action_kernel: str | np.ndarray, n_actions: int, owner: str) -> np.ndarray:
    """The (A, A) action kernel: identity for "delta", else a checked PSD matrix."""
    if isinstance(action_kernel, str):  # "delta" (validated by the constraint table)
        return np.eye(n_actions)
    K = np.asarray(action_kernel, dtype=np.float64)
    if K.shape != (n_actions, n_actions) or not np.isfinite(K).all():
        raise InvalidParameterError(
            f"The 'action_kernel' parameter of {owner} must be 'delta' or a finite "
            f"({n_actions}, {n_actions}) matrix for this environment's {n_actions} actions. "
            f"Got shape {K.shape!r} instead."
        )
    if not np.allclose(K, K.T, rtol=0, atol=1e-12) or np.linalg.eigvalsh(K).min() < -1e-10:
        raise InvalidParameterError(
            f"The 'action_kernel' parameter of {owner} must be symmetric positive "
            f"semi-definite. Got {K.tolist()!r} instead."
        )
    return K


def tile_rows(n_cols: int) -> int:
    """Rows per tile of a streamed product with ``n_cols`` columns.

    OpenBLAS's dgemm with a handful of right-hand columns falls off a cliff (to about a
    third of the memory bandwidth, measured here) once a panel exceeds roughly 2^16 - 2^17
    elements; tiles of about 64k elements keep it at streaming speed.
    """
    return int(np.clip(65536 // max(n_cols, 1), 8, 512))


def stream_matmul(
    n_rows: int,
    block: Callable[[int, int], np.ndarray],
    W: np.ndarray,
    out: np.ndarray | None = None,
    rows_per_tile: int | None = None,
) -> np.ndarray:
    """``M @ W`` for a tall matrix ``M`` given by ``block(start, stop) -> M[start:stop]``.

    Used on the kernel cache (``block`` returns a view, so the product streams the cache
    from memory once at bandwidth speed) and on kernel rows computed on the fly.

    Parameters
    ----------
    n_rows : int
    block : callable (start, stop) -> ndarray of shape (stop - start, n)
    W : ndarray of shape (n, k)
    out : ndarray of shape (n_rows, k) or None
    rows_per_tile : int or None
        Defaults to :func:`tile_rows` of ``n``.

    Returns
    -------
    ndarray of shape (n_rows, k)
    """
    k = W.shape[1]
    if out is None:
        out = np.empty((n_rows, k))
    if W.shape[0] == 0:
        out[:] = 0.0
        return out
    step = rows_per_tile or tile_rows(W.shape[0])
    for s in range(0, n_rows, step):
        e = min(s + step, n_rows)
        np.matmul(block(s, e), W, out=out[s:e])
    return out


def blas_threads(n: int | None = 1) -> Any:
    """Context limiting BLAS to ``n`` threads (threadpoolctl, when installed).

    The learners' BLAS calls are many small triangular solves and memory-bound products;
    multi-threaded OpenBLAS makes the small solves up to 200x slower on a loaded machine
    (measured here: 8.3 ms vs 0.04 ms for a 30 x 30 solve with 50 right-hand sides), and one
    thread already reaches the memory bandwidth in the streamed products.
    """
    if n is None:
        return contextlib.nullcontext()
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl ships with scikit-learn
        return contextlib.nullcontext()
    return threadpool_limits(limits=int(n), user_api="blas")
