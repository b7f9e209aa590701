"""Incremental kernel ridge regression per group (action block), exact and Nyström.

Both models hold a set of *centers* (the points whose coefficients define the mean) and give,
for a kernel row ``k_c = k(z, centers)``::

    mu(z)      = k_c . alpha
    s(z)       = k(z, z) - q(k_c)          (unscaled posterior variance)
    sigma(z)^2 = s(z) / lam                (RA-UCB Eq. (8), Yang et al. 2020 Eq. (4.5))

Exact (every data point is a center)::

    alpha = (K + lam I)^-1 y,   q(k_c) = k_c^T (K + lam I)^-1 k_c

kept as a Cholesky factor grown by bordering: adding a point costs O(n^2), not O(n^3).
Nyström / subset of regressors with landmarks U (a subset of the data), data X::

    S = K_UX K_XU,  B = S + lam K_UU
    alpha = B^-1 S K_UU^-1 y_U      (targets y_U at the landmarks, interpolated to the data)
    q(k_c) = k_c^T K_UU^-1 k_c - lam k_c^T B^-1 k_c

(with every data point a landmark both are equal to the exact model). This is the
deterministic-training-conditional variance: the Nyström residual ``k - k_c^T K_UU^-1 k_c`` is
kept as unexplained variance, so sigma does not fall to zero far from the landmarks as the plain
subset-of-regressors variance does. It can still be below the exact posterior variance (with
few landmarks, by about a tenth of sigma in small examples), so the bonus of a low-rank solver
is only approximately the exact one.

Adding a point changes ``s`` at any fixed z by a sum of rank-one terms,
``s += coef * (k(z, centers) . v)^2``; :meth:`add` returns those ``(v, coef)`` so that the
caller can update the variance at every cached sample point in one streamed product.

References
----------
Rasmussen & Williams. Gaussian Processes for Machine Learning, 2006, Eq. (2.25)-(2.26) and
§8.3.1 (subset of regressors). Csató & Opper. Sparse on-line Gaussian processes. Neural
Computation 14, 2002 (sequential rank-one updates, novelty test for the basis).
Lam, Verma, Low, Jaillet, ICLR 2023, Eq. (8).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.linalg.lapack import dtrtri, dtrtrs

from riskrl.agents._blas import trmm_right_transposed, trmv_lower
from riskrl.errors import InvalidParameterError

__all__ = ["ExactGroup", "NystromGroup", "Update", "quad_terms"]

def solve_triangular(F: np.ndarray, b: np.ndarray, lower: bool = True, trans: str = "N",
                     check_finite: bool = False, overwrite_b: bool = False) -> np.ndarray:
    """``F^-1 b`` (or ``F^-T b``) for a lower-triangular Fortran-ordered F (LAPACK trtrs,
    without scipy's input checks: this is called thousands of times per episode)."""
    x, info = dtrtrs(F, b, lower=int(lower), trans=1 if trans == "T" else 0,
                     overwrite_b=int(overwrite_b))
    if info != 0:  # pragma: no cover - only for a singular factor
        raise np.linalg.LinAlgError(f"singular triangular factor (trtrs info={info})")
    return x


Update = tuple[np.ndarray, float]
"""``(v, coef)``: the variance at z changes by ``coef * (k(z, centers) . v)^2``."""

KernelFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``kz(X1, a1, X2, a2)``: product kernel between scaled states with actions."""


def _grow_square(buf: np.ndarray, n: int) -> np.ndarray:
    if n < buf.shape[0]:
        return buf
    new = np.zeros((max(8, 2 * buf.shape[0]),) * 2)
    new[: buf.shape[0], : buf.shape[0]] = buf
    return new


def _grow_rows(buf: np.ndarray, n: int) -> np.ndarray:
    if n < buf.shape[0]:
        return buf
    new = np.zeros((max(8, 2 * buf.shape[0]),) + buf.shape[1:], dtype=buf.dtype)
    new[: buf.shape[0]] = buf
    return new


class _Cholesky:
    """Lower Cholesky factor L of an SPD matrix grown one row/column at a time (bordering),
    kept as its inverse L^-1 in a Fortran-ordered buffer with spare capacity.

    Bordering ``A' = [[A, b], [b^T, c]]``: with ``l = L^-1 b``, ``w = A^-1 b = L^-T l`` and
    ``d = sqrt(c - l.l)``, ``L'^-1 = [[L^-1, 0], [-w^T / d, 1 / d]]`` (the new row costs nothing
    beyond w, which the variance update needs anyway). Solves are products with L^-1: no
    factor is copied when the matrix grows, and every product reads the buffer in place.
    """

    def __init__(self):
        self._buf = np.zeros((0, 0), order="F")
        self.n = 0

    @property
    def Finv(self) -> np.ndarray:
        """L^-1 (n, n), a Fortran-ordered view of the buffer (leading dimension = capacity)."""
        return self._buf[: self.n, : self.n]

    def factor(self) -> np.ndarray:
        """L itself (a fresh Fortran-ordered array; for export and checks only)."""
        return inverse_factor(np.asfortranarray(self.Finv))

    def solve_lower(self, b: np.ndarray) -> np.ndarray:
        """L^-1 b (a fresh array)."""
        return trmv_lower(self.Finv, np.array(b, dtype=np.float64))

    def solve(self, b: np.ndarray) -> np.ndarray:
        """A^-1 b = L^-T L^-1 b (a fresh array; two triangular products, BLAS trmv, which
        read the triangle of L^-1 only)."""
        Finv = self.Finv
        return trmv_lower(Finv, trmv_lower(Finv, np.array(b, dtype=np.float64)), trans=True)

    def border(self, b: np.ndarray, c: float) -> tuple[np.ndarray, float]:
        """Append the column ``b`` and diagonal ``c``; return ``(A^-1 b, Schur complement)``."""
        n = self.n
        Finv = self.Finv
        l_vec = self.solve_lower(b)
        w = trmv_lower(Finv, l_vec.copy(), trans=True)
        schur = float(c - l_vec @ l_vec)
        d = np.sqrt(max(schur, 1e-300))
        if n >= self._buf.shape[0]:
            new = np.zeros((max(16, 2 * n),) * 2, order="F")
            new[:n, :n] = Finv
            self._buf = new
        self._buf[n, :n] = w / -d
        self._buf[n, n] = 1.0 / d
        self.n = n + 1
        return w, schur


class ExactGroup:
    """Exact kernel ridge regression on one block: every data point is a center.

    Parameters
    ----------
    lam : float > 0
        The ridge ``lam`` of (K + lam I).
    owner : str, default="the kernel learner"
        Who asks, for the message when (K + lam I) loses its precision.
    lam_is_default : bool, default=False
        Whether ``lam`` is the learner's default (1 + 1/T), for that message.
    """

    is_exact = True

    def __init__(self, lam: float, owner: str = "the kernel learner",
                 lam_is_default: bool = False):
        self.lam = float(lam)
        self.owner, self.lam_is_default = owner, lam_is_default
        self.chol = _Cholesky()
        self.n_centers = 0

    def add(self, kvec: np.ndarray, kself: float, x: np.ndarray, a: int, kz: KernelFn
            ) -> tuple[bool, list[Update]]:
        """Add the point z with ``kvec = k(z, centers)``, ``kself = k(z, z)``.

        Returns ``(True, [(v, coef)])`` with ``v = [-(K + lam I)^-1 kvec, 1]`` and
        ``coef = -1 / (kself + lam - kvec^T (K + lam I)^-1 kvec)``: the posterior update
        ``s(z') -= c(z', z)^2 / (c(z, z) + lam)`` of Gaussian-process regression.
        """
        w, schur = self.chol.border(kvec, kself + self.lam)
        # In exact arithmetic schur >= lam; computed, it carries an error of about 1e-16 (the
        # cancellation in kself + lam - ||l||^2). Below 1e-9 of kself + lam (a repeated state
        # with a tiny lam) the factor has lost most of its digits: Q came out NaN, or off by
        # 1e-2, or -1 / schur divided by zero.
        if not schur > 1e-9 * (kself + self.lam):
            where = (f"at center {self.n_centers + 1} (a state close to or equal to earlier "
                     f"ones) the system K + lam I lost its precision (pivot {schur:.3g}, below "
                     f"1e-9 of k(z, z) + lam, with k(z, z) = {kself:.3g})")
            if self.lam_is_default:
                raise InvalidParameterError(
                    f"{self.owner}: the kernel's scale dwarfs the ridge lam = {self.lam:.6g} "
                    f"(the default 1 + 1/T): {where}. Scale the kernel down (an action-kernel "
                    "matrix of that size), or pass lam >= 1e-8 * k(z, z).")
            raise InvalidParameterError(
                f"The 'lam' parameter of {self.owner} is too small for this data: lam = "
                f"{self.lam!r}, and {where}. Use lam >= 1e-8 * k(z, z), or the default "
                "(lam=None: 1 + 1/T).")
        self.n_centers += 1
        v = np.append(-w, 1.0)
        return True, [(v, -1.0 / schur)]

    def coefficients(self, y: np.ndarray) -> np.ndarray:
        """alpha = (K + lam I)^-1 y."""
        return self.chol.solve(y)

    def inverse_terms(self) -> list[tuple[np.ndarray, float]]:
        """q(k_c) = sum_i c_i ||F_i^-1 k_c||^2 as ``[(F_i^-1, c_i)]``: here
        [(chol(K + lam I)^-1, 1)]."""
        return [(self.chol.Finv, 1.0)] if self.n_centers else []

    def quad(self, Kc: np.ndarray, overwrite: bool = False) -> np.ndarray:
        """q(k_c) = k_c^T (K + lam I)^-1 k_c for each row of ``Kc`` (destroyed if overwrite)."""
        return quad_terms(self.inverse_terms(), Kc, overwrite)


class NystromGroup:
    """Subset-of-regressors kernel ridge regression with online landmark selection.

    A data point becomes a landmark (a center) when the group has fewer than ``capacity``
    landmarks and its Nyström residual ``k(z, z) - k_U^T K_UU^-1 k_U`` exceeds
    ``tol * k(z, z)`` (the novelty test of Csató & Opper 2002).

    Parameters
    ----------
    lam : float > 0
    capacity : int >= 1
        Most landmarks of this group (its rank).
    tol : float in [0, 1)
        Relative novelty threshold.
    """

    is_exact = False

    def __init__(self, lam: float, capacity: int, tol: float, d: int):
        self.lam = float(lam)
        self.capacity = int(capacity)
        self.tol = float(tol)
        self.K = _Cholesky()  # K_UU
        self.S = np.zeros((8, 8))
        self.B = np.zeros((8, 8))
        self.U = np.zeros((8, d))
        self.Ua = np.zeros(8, dtype=np.intp)
        self.X = np.zeros((8, d))  # every data point of the group (for S's new columns)
        self.Xa = np.zeros(8, dtype=np.intp)
        self.n_data = 0
        self.n_centers = 0
        self._B_chol: np.ndarray | None = None
        self._B_inv: np.ndarray | None = None

    def _b_factor(self) -> np.ndarray:
        if self._B_chol is None:
            M = self.n_centers
            self._B_chol = np.asfortranarray(np.linalg.cholesky(self.B[:M, :M]))
        return self._B_chol

    def _b_solve(self, b: np.ndarray) -> np.ndarray:
        if self.n_centers == 0:
            return np.zeros_like(b)
        F = self._b_factor()
        z = solve_triangular(F, b, lower=True, check_finite=False)
        return solve_triangular(F, z, lower=True, trans="T", check_finite=False)

    def add(self, kvec: np.ndarray, kself: float, x: np.ndarray, a: int, kz: KernelFn
            ) -> tuple[bool, list[Update]]:
        """Add the data point z = (x, a) with ``kvec = k(z, landmarks)``.

        Returns ``(became_landmark, updates)``; the ``v`` of every update has one entry per
        landmark after the call.
        """
        M, lam = self.n_centers, self.lam
        self.X = _grow_rows(self.X, self.n_data)
        self.Xa = _grow_rows(self.Xa, self.n_data)
        self.X[self.n_data], self.Xa[self.n_data] = x, a
        self.n_data += 1
        updates: list[Update] = []
        if M:  # B += u u^T  (S += u u^T): s -= lam (k . B^-1 u)^2 / (1 + u^T B^-1 u)
            v1 = self._b_solve(kvec)
            updates.append((v1, -lam / (1.0 + float(kvec @ v1))))
            self.S[:M, :M] += np.outer(kvec, kvec)
            self.B[:M, :M] += np.outer(kvec, kvec)
            self._B_chol = self._B_inv = None
        resid = kself - (float(kvec @ self.K.solve(kvec)) if M else 0.0)
        if M >= self.capacity or resid <= max(self.tol * kself, 1e-10):
            return False, updates
        # New landmark: border K_UU, S and B.
        wK, sK = self.K.border(kvec, kself)
        updates.append((np.append(-wK, 1.0), -1.0 / sK))
        kx_data = kz(self.X[: self.n_data], self.Xa[: self.n_data], x[None], np.array([a]))[:, 0]
        s_col = kz(self.U[:M], self.Ua[:M], self.X[: self.n_data],
                   self.Xa[: self.n_data]) @ kx_data if M else np.zeros(0)
        s_nn = float(kx_data @ kx_data)
        b = s_col + lam * kvec
        b_nn = s_nn + lam * kself
        wB = self._b_solve(b)
        sB = b_nn - float(b @ wB)
        updates.append((np.append(-wB, 1.0), lam / sB))
        for name in ("S", "B"):
            setattr(self, name, _grow_square(getattr(self, name), M))
        self.S[M, :M] = self.S[:M, M] = s_col
        self.S[M, M] = s_nn
        self.B[M, :M] = self.B[:M, M] = b
        self.B[M, M] = b_nn
        self.U = _grow_rows(self.U, M)
        self.Ua = _grow_rows(self.Ua, M)
        self.U[M], self.Ua[M] = x, a
        self.n_centers = M + 1
        self._B_chol = self._B_inv = None
        # Earlier updates were over M landmarks; pad them to M + 1.
        updates = [(np.append(v, 0.0) if v.shape[0] == M else v, c) for v, c in updates]
        return True, updates

    def coefficients(self, y: np.ndarray) -> np.ndarray:
        """alpha = B^-1 S K_UU^-1 y_U."""
        M = self.n_centers
        if M == 0:
            return np.zeros(0)
        return self._b_solve(self.S[:M, :M] @ self.K.solve(y))

    def inverse_terms(self) -> list[tuple[np.ndarray, float]]:
        """q(k_c) = ||chol(K_UU)^-1 k_c||^2 - lam ||chol(B)^-1 k_c||^2 as
        ``[(F_i^-1, c_i)]``."""
        if self.n_centers == 0:
            return []
        if self._B_inv is None:
            self._B_inv = inverse_factor(self._b_factor())
        return [(self.K.Finv, 1.0), (self._B_inv, -self.lam)]

    def quad(self, Kc: np.ndarray, overwrite: bool = False) -> np.ndarray:
        """q(k_c) = k_c^T K_UU^-1 k_c - lam k_c^T B^-1 k_c for each row of ``Kc``."""
        return quad_terms(self.inverse_terms(), Kc, overwrite)


def inverse_factor(F: np.ndarray) -> np.ndarray:
    """The inverse of a lower-triangular factor (LAPACK trtri), Fortran-ordered."""
    if F.shape[0] == 0:
        return np.zeros((0, 0), order="F")
    inv, info = dtrtri(np.asfortranarray(F), lower=1)
    if info != 0:  # pragma: no cover - only for a singular factor
        raise np.linalg.LinAlgError(f"singular triangular factor (trtri info={info})")
    return np.asfortranarray(inv)


def quad_terms(inv_terms: list[tuple[np.ndarray, float]], Kc: np.ndarray,
               overwrite: bool = False) -> np.ndarray:
    """Row-wise ``sum_i c_i ||F_i^-1 k||^2`` over the rows k of ``Kc``, given the inverse
    lower factors F_i^-1: a triangular matrix product (BLAS trmm, GIL released: see
    :mod:`riskrl.agents._blas`). Measured here for 60-600 centers and 2048 rows, trmm runs at
    42-62 GFLOP/s on one core against 13-23 for the triangular solve with F_i and 17-38 for
    dense products over row blocks of F_i^-1. With ``overwrite`` the last product runs in
    place in a C-contiguous ``Kc``. A single row takes triangular matrix-vector products
    (trmv) instead."""
    out = np.zeros(Kc.shape[0])
    if Kc.shape[0] == 0:
        return out
    if Kc.shape[0] == 1:  # one row (acting): triangular matrix-vector products
        for Finv, c in inv_terms:
            z = trmv_lower(Finv, np.array(Kc[0], dtype=np.float64))
            out += c * (z @ z)
        return out
    for i, (Finv, c) in enumerate(inv_terms):
        last = overwrite and i == len(inv_terms) - 1 and Kc.flags.c_contiguous
        Z = trmm_right_transposed(Finv, Kc if last else np.array(Kc, order="C"))
        out += c * np.einsum("ij,ij->j", Z, Z)
    return out
