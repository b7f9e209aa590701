"""The kernel cache of the exact incremental solver (``resample="once"``), one block per group.

For step h it holds ``k_X(x', c)`` between every kept (live) next state x' of step h's pairs and
every regression center c of step h + 1, split by the action groups of step h + 1 (one group
per action for the delta action kernel). Block g is stored *centers x next states*
(C order), so that everything the backward pass needs from it is a row-vector product that
reads the block once, front to back::

    mu_a(x')  = alpha_g . block_g[:, x']         (one gemv per group, per episode)
    c(x')     = v . block_g[:, x']               (the rank-one variance update of a new center)

Measured here (OpenBLAS 0.3.31, one thread, 50,000 next states x 250 centers): a row-vector
product over a block stored this way streams at 15-16 GB/s, the speed of a plain numpy sum;
the same numbers from a (next states x centers) layout with all actions' coefficients as the
right-hand columns stream at 8-10 GB/s (OpenBLAS's small-N dgemm), which made the solver
1.5-2x slower than its memory-traffic floor.

A new center appends one row (its kernel to the R kept next states), new next states append
columns (their kernel to the group's centers). Capacities are reserved generously (up to about
1 GiB of address space per block, doubling beyond) so that blocks are rarely copied; only the
written rows of a block become resident memory.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["KernelCache", "SPLIT_MIN_STATES"]

SPLIT_MIN_STATES = 8192
"""Fewest kept next states for which the products are split across two threads."""


class KernelCache:
    """Per-group blocks ``block_g[i, j] = k_X(x'_j, c_{g,i})`` of one step.

    Parameters
    ----------
    n_groups : int
        Action groups of the next step (A for the delta action kernel, else 1).
    max_centers : int
        Most centers a group of the next step can hold (caps the row capacity).
    max_states : int
        Most kept next states of this step (caps the column capacity).
    """

    def __init__(self, n_groups: int, max_centers: int, max_states: int):
        self.blocks = [np.empty((0, 0)) for _ in range(n_groups)]
        self.n = [0] * n_groups
        self.R = 0
        self.max_centers = max(1, int(max_centers))
        self.max_states = max(1, int(max_states))

    @property
    def nbytes(self) -> int:
        """Bytes the blocks hold in memory: every started row spans the full column capacity
        (only written pages are resident; with transparent huge pages that is whole rows)."""
        return sum(8 * n * b.shape[1] for n, b in zip(self.n, self.blocks, strict=True))

    def growth(self, g: int | None, n_states: int) -> tuple[list[tuple[int, int]], int]:
        """New block shapes needed for one more center of group g (or none) and ``n_states``
        columns, and :attr:`nbytes` after that center (``(shapes, new_nbytes)``).

        Capacities are generous (a block reserves up to about 1 GiB of address space, of
        which only the written rows become resident), so that blocks are rarely copied.
        """
        shapes = []
        total = 0
        cols = self.blocks[0].shape[1]
        if n_states > cols:
            cols = min(self.max_states, max(n_states, 2 * cols, 1 << 16))
        for k, b in enumerate(self.blocks):
            rows = b.shape[0] if b.shape[1] == cols else 0
            need = self.n[k] + (1 if k == g else 0)
            if need > b.shape[0] or rows == 0:
                rows = min(self.max_centers, max(need, 2 * b.shape[0], (1 << 27) // max(cols, 1)))
            shapes.append((rows, cols))
            total += 8 * need * cols
        return shapes, total

    def reserve(self, shapes: list[tuple[int, int]]) -> None:
        """Grow the blocks to ``shapes`` (from :meth:`growth`), keeping their contents."""
        for k, (rows, cols) in enumerate(shapes):
            old = self.blocks[k]
            if old.shape == (rows, cols):
                continue
            new = np.empty((rows, cols))
            new[: self.n[k], : self.R] = old[: self.n[k], : self.R]
            self.blocks[k] = new

    def add_center(self, g: int, column: np.ndarray) -> None:
        """Append the kernel between the ``R`` kept next states and a new center of group g."""
        self.blocks[g][self.n[g], : self.R] = column
        self.n[g] += 1

    def add_states(self, per_group: list[np.ndarray]) -> None:
        """Append next states: ``per_group[g]`` is their kernel to group g's centers,
        shape (new states, n_g)."""
        R0 = self.R
        R1 = R0 + per_group[0].shape[0]
        for g, Kg in enumerate(per_group):
            if self.n[g]:
                self.blocks[g][: self.n[g], R0:R1] = Kg.T
        self.R = R1

    def products(self, g: int, W: np.ndarray, pool: Any = None) -> np.ndarray:
        """``W @ block_g`` for W of shape (k, n_g): shape (k, R).

        For k = 1 a row-vector product (gemv) that streams the block at bandwidth speed; for
        k > 1 on one thread, small products over column chunks of about 2 MiB (8-9 GB/s
        here). With a thread pool, one output row per thread as a gemv over the whole block
        (two threads reading the same block together reach 15-16 GB/s here), or for k = 1
        the two column halves (split at a multiple of 64 columns: the same arithmetic per
        entry). The k > 1 forms round differently (gemm vs gemv), so results with and without
        a pool agree to about 1e-15 relative, and bit for bit for a given ``n_jobs``.
        """
        block = self.blocks[g][: self.n[g], : self.R]
        k, R = W.shape[0], self.R
        out = np.empty((k, R))
        if pool is None or R < SPLIT_MIN_STATES:
            if k == 1:
                np.matmul(W[0], block, out=out[0])
            else:  # column chunks of about 2 MiB (few calls; a small dgemm each)
                step = max(256, (1 << 21) // max(8 * block.shape[0], 1))
                for s in range(0, R, step):
                    np.matmul(W, block[:, s:s + step], out=out[:, s:s + step])
        elif k == 1:
            half = (R // 2) // 64 * 64
            list(pool.map(lambda se: np.matmul(W[0], block[:, se[0]:se[1]],
                                               out=out[0, se[0]:se[1]]), ((0, half), (half, R))))
        else:
            list(pool.map(lambda j: np.matmul(W[j], block, out=out[j]), range(k)))
        return out
