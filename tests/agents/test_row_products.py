"""The compiled cache products of the exact solver (riskrl.agents._row_products)."""

from __future__ import annotations

import numpy as np
import pytest

from riskrl.agents import _row_products
from riskrl.agents._row_products import block_rows_product

try:
    from ._gil import assert_releases_the_gil
except ImportError:  # tests/agents is not a package
    from _gil import assert_releases_the_gil


def _block(n, cols, seed, spare=(3, 11)):
    """A C-ordered block with spare rows and columns (NaN: they must never be read)."""
    rng = np.random.default_rng(seed)
    block = np.full((n + spare[0], cols + spare[1]), np.nan)
    block[:n, :cols] = rng.normal(size=(n, cols))
    return block


@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("n", [0, 1, 3, 4, 5, 8, 11, 250])
def test_equals_an_independent_sum(k, n):
    """Whole groups of four rows and every ragged remainder (n mod 4 = 0..3), a column range
    inside the block: the same as einsum's summation to rounding, NaN spare entries unread."""
    cols, start, stop = 301, 17, 290
    block = _block(n, cols, seed=10 * k + n)
    W = np.random.default_rng(n).normal(size=(k, n))
    B = block[:n, start:stop]
    want = np.einsum("kn,nr->kr", W, B)
    out = np.full((k, stop - start), 1e300)  # old contents are ignored
    got = block_rows_product(W, block, n, start, stop, out)
    assert got is out
    scale = 1e-14 * max(1.0, (np.abs(W) @ np.abs(B)).max()) if n else 0.0
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=scale)
    if n == 0:
        np.testing.assert_array_equal(got, 0.0)


def test_integer_data_is_exact():
    """Integer data: every sum is exact, so any wrong row, offset or stride shows."""
    rng = np.random.default_rng(3)
    n, cols = 4 * 7 + 3, 1000
    block = np.zeros((n + 2, cols + 24))
    block[:n, :cols] = rng.integers(-8, 9, size=(n, cols))
    W = rng.integers(-8, 9, size=(2, n)).astype(np.float64)
    for k in (1, 2):
        out = np.empty((k, cols - 5))
        block_rows_product(W[:k], block, n, 5, cols, out)
        np.testing.assert_array_equal(out, W[:k].astype(int) @ block[:n, 5:cols].astype(int))


@pytest.mark.parametrize("k", [1, 2])
def test_column_ranges_give_the_same_numbers_bit_for_bit(k):
    """Each column's sum has one fixed order: splitting the columns (threads) changes nothing."""
    n, cols = 37, 5000
    block = _block(n, cols, seed=k)
    W = np.random.default_rng(1).normal(size=(k, n))
    whole = block_rows_product(W, block, n, 0, cols, np.empty((k, cols)))
    parts = [block_rows_product(W, block, n, s, e, np.empty((k, e - s)))
             for s, e in [(0, 1), (1, 1000), (1000, 1001), (1001, 3333), (3333, cols)]]
    np.testing.assert_array_equal(np.hstack(parts), whole)


def test_rejects_mismatched_shapes():
    block = _block(5, 20, seed=0)
    W = np.ones((1, 5))
    with pytest.raises(ValueError, match="do not match n=4"):
        block_rows_product(W, block, 4, 0, 20, np.empty((1, 20)))
    with pytest.raises(ValueError, match=r"do not match n=5 and columns \[0, 20\)"):
        block_rows_product(W, block, 5, 0, 20, np.empty((1, 19)))
    with pytest.raises(ValueError, match="C-contiguous float64"):
        block_rows_product(W, np.asfortranarray(block), 5, 0, 20, np.empty((1, 20)))
    with pytest.raises(ValueError, match="holding rows"):
        block_rows_product(W, block, 5, 0, block.shape[1] + 1,
                           np.empty((1, block.shape[1] + 1)))


def test_releases_the_gil():
    """A Python loop on the main thread keeps running while a product runs on another."""
    block = _block(2000, 20000, seed=5, spare=(0, 0))
    W = np.ones((2, 2000))
    out = np.empty((2, 20000))
    block_rows_product(W, block, 2000, 0, 10, out[:, :10])  # (compiled before timing)
    assert_releases_the_gil(block_rows_product, (W, block, 2000, 0, 20000, out))


def test_numba_is_imported_only_at_the_first_product():
    """Importing riskrl (and the agents) does not import numba: only a product does."""
    import subprocess
    import sys

    code = ("import sys, riskrl.agents, riskrl.agents._row_products as r; "
            "print('numba' in sys.modules); r._compiled(); print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "True"]
    assert set(_row_products.__all__) == {"block_rows_product", "fold_action_values",
                                          "use_compiled", "COMPILED_MIN_ENTRIES"}


@pytest.mark.parametrize("k, first", [(1, True), (1, False), (2, True), (2, False)])
def test_fold_action_values_is_the_numpy_passes_bit_for_bit(k, first):
    """The compiled pass of one action equals the general path's numpy passes exactly:
    product, variance update on the kept columns, bonus where s2 changed, running maximum."""
    from riskrl.agents._row_products import fold_action_values

    rng = np.random.default_rng(k + 2 * first)
    n, cols, start, stop = 29, 700, 40, 650
    m = stop - start
    n_old, lo = 400, 0 if k == 2 else 400
    block = _block(n, cols, seed=7)
    W = rng.normal(size=(k, n))
    coef, beta, lam = -0.37, 1.3, 1.001
    s2 = rng.random(m) - 0.05  # a few negative (rounding): clipped at 0 in the bonus
    bonus = rng.random(m)
    V = rng.normal(size=m)
    # the general path, as _values_range runs it
    s2_want, bonus_want, V_want = s2.copy(), bonus.copy(), V.copy()
    prods = block_rows_product(W, block, n, start, stop, np.empty((k, m)))
    if k == 2:
        c = prods[1, :n_old].copy()
        c *= c
        c *= coef
        s2_want[:n_old] += c
    b = np.maximum(s2_want[lo:], 0.0)
    b /= lam
    np.sqrt(b, out=b)
    b *= beta
    bonus_want[lo:] = b
    q = prods[0] + bonus_want
    V_want = q if first else np.maximum(V_want, q)
    out = np.empty((k, m))
    fold_action_values(W, block, n, start, stop, coef, n_old, lo, s2, bonus, beta, lam, V,
                       first, out)
    np.testing.assert_array_equal(s2, s2_want)
    np.testing.assert_array_equal(bonus, bonus_want)
    np.testing.assert_array_equal(V, V_want)
    np.testing.assert_array_equal(out, prods)
    with pytest.raises(ValueError, match="one or two rows"):
        fold_action_values(np.ones((3, n)), block, n, start, stop, coef, n_old, lo, s2, bonus,
                           beta, lam, V, first, np.empty((3, m)))
    with pytest.raises(ValueError, match=r"must have shape \(610,\)"):
        fold_action_values(W, block, n, start, stop, coef, n_old, lo, s2[1:], bonus, beta,
                           lam, V, first, out)
