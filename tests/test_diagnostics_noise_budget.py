"""The galaxy-matched split of sigma_m (training.diagnostics.m_noise_budget, docs/method.md 11.1)."""

import numpy as np
import pytest

from training.diagnostics.m_noise_budget import pair_parts


def test_pair_parts_split_the_difference_of_weighted_sums():
    # a: 4 rows, b: 4 rows; pairs (0,0) both selected, (1,1) crosses a cut, (2,2) flagged in
    # b only; a[3] and b[3] have no partner.
    e_a = np.array([0.10, 0.30, -0.20, 0.05])
    e_b = np.array([0.08, 0.28, -0.21, 0.40])
    w_a = np.array([1.0, 1.0, 1.0, 1.0])
    w_b = np.array([1.0, 0.0, 0.0, 1.0])
    bad_a = np.zeros(4, bool)
    bad_b = np.array([False, False, True, False])
    i = j = np.arange(3)
    parts = pair_parts(e_a, w_a, bad_a, e_b, w_b, bad_b, i, j)
    assert parts["shape"] == pytest.approx(0.02 + 0.5 * 0.02 + 0.5 * 0.01)
    assert parts["cut"] == pytest.approx(0.29)
    assert parts["flag"] == pytest.approx(-0.205)
    assert parts["unmatched"] == pytest.approx(0.05 - 0.40)
    assert sum(parts.values()) == pytest.approx(np.sum(w_a * e_a) - np.sum(w_b * e_b))
