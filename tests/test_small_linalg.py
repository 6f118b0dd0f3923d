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
