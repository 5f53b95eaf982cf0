"""Depth discontinuities of a capture (``model.discontinuities: detect``): the neighbour pairs
that lie on different surfaces — an occluding step, a tube in front of another — found at the
start from the least-squares normals by bilateral normal integration (Cao et al., ECCV 2022;
docs/model.md, Depth discontinuities).

A step is invisible in the normals of either side but makes their slopes non-integrable across
it: the bilateral reweighting gives the pair across the step a weight near 0.  Pairs whose
weight falls below :data:`CUT_BELOW` become :attr:`sfs_jax.scene.Scene.cuts`, and no finite
difference of the fit spans them (:mod:`sfs_jax.model.geometry`).  The cuts come from the
images (through the normals), never from ground truth.
"""

from __future__ import annotations

import numpy as np

from ..integration import bilateral_integrate_normals
from ..integration_bilateral import pair_cut_strength

__all__ = ["CUT_BELOW", "detect_cuts", "cuts_report"]

#: a pair is cut where its bilateral weight 1 + w⁺_i − w⁺_j falls below this (1: uniform)
CUT_BELOW = 0.5


def detect_cuts(normals, mask, camera, median_depth) -> tuple[np.ndarray, np.ndarray]:
    """(cuts (2, H, W) bool, depth (H, W)): the pairs whose bilateral weight is below
    :data:`CUT_BELOW`, and the bilateral integration's depth, which keeps the steps (median
    ``median_depth``)."""
    depth, weights = bilateral_integrate_normals(normals, mask, camera, median_depth)
    cuts = pair_cut_strength(weights, np.asarray(mask, bool)) > 1.0 - CUT_BELOW
    return cuts, np.asarray(depth)


def cuts_report(cuts, mask) -> dict:
    """report.json's ``start.discontinuities``: the cut pairs along u and v, and their share of
    the pairs inside the mask."""
    m = np.asarray(mask, bool)
    pairs = int((m[:, :-1] & m[:, 1:]).sum() + (m[:-1] & m[1:]).sum())
    n_u, n_v = (int(np.count_nonzero(c)) for c in np.asarray(cuts, bool))
    return {"cut_pairs_u": n_u, "cut_pairs_v": n_v, "share": (n_u + n_v) / max(pairs, 1), "below_weight": CUT_BELOW}
