"""The hand-written small linear algebra against numpy's, on random systems of the hot path's sizes."""

from __future__ import annotations

import numpy as np
import pytest

from mmtrack.small_linalg import sandwich


@pytest.mark.parametrize("rows, inner", [(2, 6), (6, 6), (16, 6), (1, 3), (12, 12)])
def test_the_sandwich_is_numpys_product_and_exactly_symmetric(rows: int, inner: int) -> None:
    """``A C A^T`` to rounding: each entry is a sum of ``inner^2`` products, so it may differ from numpy's
    (another order of summation) by a few units of the last place of the sum of their magnitudes."""
    rng = np.random.default_rng(rows * 100 + inner)
    for _ in range(20):
        A = rng.normal(size=(rows, inner)) * 10.0 ** rng.uniform(-3, 3)
        root = rng.normal(size=(inner, inner))
        C = root @ root.T
        ours = sandwich(A, C)
        np.testing.assert_array_equal(ours, ours.T)
        magnitude = np.abs(A) @ np.abs(C) @ np.abs(A).T
        assert np.all(np.abs(ours - A @ C @ A.T) <= 8 * inner * np.finfo(float).eps * magnitude)


def test_a_reused_factor_buffer_gives_the_fresh_factor_and_solution() -> None:
    """The fit factors one 12x12 system after another into one buffer: what an earlier system (or a failed,
    indefinite one) left there must not reach the next factor or solution."""
    from mmtrack.small_linalg import cholesky, cholesky_into, cholesky_solve, cholesky_solve_into

    rng = np.random.default_rng(4)
    L, y, x = np.zeros((12, 12)), np.empty(12), np.empty(12)
    for case in range(30):
        B = rng.normal(size=(12, 12))
        A = B @ B.T + 0.1 * np.eye(12) if case % 5 else B + B.T  # every fifth indefinite
        b = rng.normal(size=12)
        fresh, positive = cholesky(A)
        assert cholesky_into(A, L) == positive
        if not positive:
            continue
        np.testing.assert_array_equal(L, fresh)
        assert np.all(np.triu(L, 1) == 0.0)
        cholesky_solve_into(L, b, y, x)
        np.testing.assert_array_equal(x, cholesky_solve(fresh, b))
        np.testing.assert_allclose(A @ x, b, rtol=0, atol=1e-9 * np.abs(A).sum(axis=1).max() * np.abs(x).max())
