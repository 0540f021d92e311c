"""The null-bias losses: scalar, leaf-exact weighted form, group loss (numpy = torch), binned
chi^2."""

import numpy as np
import pytest
import torch
from scipy import optimize, stats

from bsm_ml.surrogate.loss import (
    binned_null_chi2,
    group_null_loss,
    group_null_loss_torch,
    leaf_target,
    null_scalar,
)


@pytest.fixture
def sample():
    rng = np.random.default_rng(11)
    s = rng.uniform(0.005, 0.1, 20000)
    t = 1.3 * s + rng.normal(0, 0.26, s.size)
    return t, s


def test_leaf_exact_form_is_the_null_condition(sample):
    """argmin_b sum s (t/s - b)^2 (found numerically) nulls sum (t - b s); weight s^2 instead
    gives the least-squares b = sum s t / sum s^2, which does not."""
    t, s = sample
    y, w = leaf_target(t, s)
    b_w = optimize.minimize_scalar(lambda b: np.sum(w * (y - b) ** 2)).x
    assert abs(np.sum(t - b_w * s)) < 1e-6 * np.sum(np.abs(t))
    assert b_w == pytest.approx(null_scalar(t, s), rel=1e-7)
    b_sq = optimize.minimize_scalar(lambda b: np.sum(w ** 2 * (y - b) ** 2)).x
    assert b_sq == pytest.approx(np.sum(s * t) / np.sum(s * s), rel=1e-7)
    # the two differ by many times the numerical tolerance on this sample
    assert abs(np.sum(t - b_sq * s)) > 1e3 * abs(np.sum(t - b_w * s))
    with pytest.raises(ValueError, match="s must be > 0"):
        leaf_target(t, np.where(s > 0.05, s, 0.0))


def test_group_loss_numpy_torch_and_loop(sample):
    t, s = sample
    b = np.random.default_rng(1).uniform(1, 2, t.size)
    r = t - b * s
    groups = np.random.default_rng(2).integers(0, 37, t.size)
    loop = sum(r[groups == g].sum() ** 2 / (t[groups == g] ** 2).sum() for g in range(37))
    assert group_null_loss(r, groups, t * t) == pytest.approx(loop, rel=1e-12)
    rt = torch.tensor(r, requires_grad=True)
    lt = group_null_loss_torch(rt, torch.tensor(groups), torch.tensor(t * t), 37)
    assert float(lt.detach()) == pytest.approx(loop, rel=1e-12)
    # gradient 2 sum_g(r) / V_g, the derivative of the chi^2
    lt.backward()
    V = np.bincount(groups, weights=t * t)
    R = np.bincount(groups, weights=r)
    np.testing.assert_allclose(rt.grad.numpy(), 2 * R[groups] / V[groups], rtol=1e-12)


def test_group_loss_minimum_nulls_every_group(sample):
    """One b per group minimising the group loss gives sum_g r = 0 in every group."""
    t, s = sample
    groups = (s * 100).astype(int)
    b = np.bincount(groups, weights=t) / np.bincount(groups, weights=s)
    r = t - b[groups] * s
    assert group_null_loss(r, groups, t * t) < 1e-20
    assert group_null_loss(t - (b[groups] + 0.01) * s, groups, t * t) > 0


def test_binned_chi2_calibrated_on_noise_and_detects_a_bias():
    """On pure noise the chi^2 follows chi^2(ndof): p-values are uniform (KS test over 200
    draws); a bias of 4 sigma per bin in half the bins is detected with p < 1e-10."""
    rng = np.random.default_rng(12)
    ps = []
    for _ in range(200):
        x = rng.uniform(size=4000)
        ps.append(binned_null_chi2(x, rng.normal(0, 1, x.size), 20)["p"])
    assert stats.kstest(ps, "uniform").pvalue > 1e-3
    x = rng.uniform(size=40000)
    r = rng.normal(0, 1, x.size) + np.where(x > 0.5, 4 / np.sqrt(2000), 0)
    out = binned_null_chi2(x, r, 20)
    assert out["p"] < 1e-10 and out["ndof"] == 20
    # discrete values: repeated quantile edges merge into fewer bins
    out = binned_null_chi2(rng.integers(0, 3, 3000).astype(float), rng.normal(size=3000))
    assert out["ndof"] <= 3
