"""Matching detections across matched variants and MetaCalibration types (diagnostics only:
the estimators never match galaxies)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from bsm_ml.metadetect.metacal import shear_matrix


def pairs(xa, ya, xb, yb, max_dist):
    """Indices (i, j) of mutual nearest neighbours closer than max_dist."""
    if len(xa) == 0 or len(xb) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    d_ab, j = cKDTree(np.column_stack([xb, yb])).query(np.column_stack([xa, ya]))
    _, i_back = cKDTree(np.column_stack([xa, ya])).query(np.column_stack([xb, yb]))
    i = np.arange(len(xa))
    ok = (d_ab < max_dist) & (i_back[j] == i)
    return i[ok], j[ok]


def unlens(x, y, g1, g2, centre):
    """Positions with the lensing of ``bsm_ml.sim.scene`` (shear about ``centre``) undone."""
    inv = np.linalg.inv(shear_matrix(g1, g2))
    u = inv @ np.stack([x - centre[0], y - centre[1]])
    return u[0] + centre[0], u[1] + centre[1]
