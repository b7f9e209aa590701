"""The kernel cache of the exact incremental solver (``resample="once"``), one block per group.

For step h it holds ``k_X(x', c)`` between every kept (live) next state x' of step h's pairs and
every regression center c of step h + 1, split by the action groups of step h + 1 (one group
per action for the delta action kernel). Block g is stored *centers x next states*
(C order), so that everything the backward pass needs from it is a row-vector product that
reads the block once, front to back::

    mu_a(x')  = alpha_g . block_g[:, x']         (every group, every episode)
    c(x')     = v . block_g[:, x']               (the rank-one variance update of a new center)

and both rows of the group that received a new center come from the same single pass (compiled
loops over four block rows at a time for blocks of at least 2^21 entries, OpenBLAS below:
:func:`riskrl.agents._row_products.block_rows_product`). Measured here (one thread, blocks of
250 x 50,000) that streams a block at 17.2 GB/s for one row and 16.8 GB/s for two, against 16.6
GB/s for a numpy sum and 18.6 GB/s for a compiled vectorised sum of the same buffers; OpenBLAS
(``dgemv``, and ``dgemm`` accumulated over panels of eight rows, the products used before)
reached 12.5-14.8 and 11.5-13 GB/s, numpy's ``W @ block`` for two rows (a small-M dgemm that
packs the block) 7-9 GB/s, and a (next states x centers) layout with the coefficients as
right-hand columns 8-10 GB/s.

A new center appends one row (its kernel to the R kept next states), new next states append
columns (their kernel to the group's centers). Capacities are reserved generously (up to about
1 GiB of address space per block, doubling beyond) so that blocks are rarely copied; only the
written rows of a block become resident memory.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._row_products import block_rows_product, use_compiled

__all__ = ["KernelCache", "SPLIT_MIN_STATES"]

SPLIT_MIN_STATES = 8192
"""Fewest kept next states for which the products are split across threads (``n_jobs``)."""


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

    def add_center(self, g: int, kernel: Any, states: np.ndarray, center: np.ndarray) -> None:
        """Append the row of a new center of group g: ``kernel(states, center[None], out=row)``
        between the ``R`` kept (scaled) next states and the center, written straight into the
        block (no temporary, no copy)."""
        kernel(states, center[None], out=self.blocks[g][self.n[g], : self.R].reshape(self.R, 1))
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

    def products(self, g: int, W: np.ndarray, start: int, stop: int, out: np.ndarray
                 ) -> np.ndarray:
        """``W @ block_g[:, start:stop]`` for W of shape (k, n_g), into ``out`` (k, stop - start).

        One pass over those columns for all k rows
        (:func:`riskrl.agents._row_products.block_rows_product`: compiled loops for k = 1, 2
        on large blocks, OpenBLAS otherwise; the GIL released). Threads take disjoint column
        ranges of the same path; the compiled loops sum every column in one fixed order (the
        same numbers whatever the ranges), the BLAS kernels may round a column near a range's
        ends differently (about 1e-16 relative).
        """
        n = self.n[g]
        W = np.ascontiguousarray(W, dtype=np.float64).reshape(-1, n)
        return block_rows_product(W, self.blocks[g], n, start, stop, out,
                                  compiled=use_compiled(n, self.R))
