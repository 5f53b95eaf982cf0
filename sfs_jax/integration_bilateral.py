"""Bilateral normal integration: least squares on one-sided differences whose weights fall
across depth discontinuities (Cao et al., ECCV 2022), iteratively reweighted
(docs/model.md, Baselines: bilateral normal integration).

Every pixel i of the mask carries up to four residuals, one per one-sided difference that stays
inside the mask, each with the slope g_i of pixel i's own normal:

    r⁺_i = c_i (z[i+1] - z[i] - g_i),    r⁻_i = c_i (z[i] - z[i-1] - g_i)       (along u and v)

(c_i the slope scale: n_z / pixel size orthographic, f·(n·d) for a pinhole, so c_i g_i = -n_x).
Their weights are w⁺_i and w⁻_i = 1 - w⁺_i, with

    w⁺_i = σ(k · ((c_i Δ⁻z_i)² - (c_i Δ⁺z_i)²)),   σ(t) = 1 / (1 + e^{-t}),

so the side whose depth difference is larger (the side across a step) loses its weight.  With
every weight ½ the problem is exactly the masked Poisson problem of
:func:`sfs_jax.integration.masked_poisson` weighted by c².  The solve alternates an exact sparse
weighted least-squares solve (SciPy, float64: warm-started conjugate gradients preconditioned by
the LU factors of an earlier step's system, refactored when they stop preconditioning well)
with the weight update until the energy stops changing.  NumPy in and out; the weights are
returned so that other solvers can share them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import InputError
from .model.geometry import pair_links, shift

__all__ = ["BilateralWeights", "bilateral_weights", "bilateral_solve", "discontinuity_strength", "pair_cut_strength"]


class BilateralWeights(NamedTuple):
    """Forward weights w⁺ (H, W) along u and along v; the backward weights are 1 - w⁺.
    ``iterations``: the reweighting steps run; ``energy``: the final weighted energy."""

    u: np.ndarray
    v: np.ndarray
    iterations: int
    energy: float


def bilateral_weights(forward, backward, k):
    """w⁺ = σ(k (backward² - forward²)) of the scaled one-sided differences (docs/model.md,
    Baselines: bilateral normal integration); the side with the larger difference loses."""
    t = np.clip(k * (np.square(backward) - np.square(forward)), -60.0, 60.0)
    return 1.0 / (1.0 + np.exp(-t))


def _difference_operators(mask, index, n):
    """Sparse one-sided difference operators (n × n, zero rows where the neighbour leaves the
    mask) and their row masks: forward/backward along u, then along v."""
    h, w = mask.shape
    ops = []
    for du, dv in ((1, 0), (0, 1)):
        for sign in (1, -1):
            su, sv = sign * du, sign * dv
            nb = np.zeros_like(mask)
            ys, ye = max(0, -sv), h - max(0, sv)
            xs, xe = max(0, -su), w - max(0, su)
            nb[ys:ye, xs:xe] = mask[ys + sv : ye + sv, xs + su : xe + su]
            ok = mask & nb
            i0 = index[ok]
            yy, xx = np.nonzero(ok)
            i1 = index[yy + sv, xx + su]
            # forward: z[i+1] - z[i]; backward: z[i] - z[i-1]
            data = np.concatenate([np.full(i0.size, -sign, float), np.full(i0.size, sign, float)])
            rows = np.concatenate([i0, i0])
            cols = np.concatenate([i0, i1])
            ops.append(sp.csr_matrix((data, (rows, cols)), shape=(n, n)))
    return ops


def _component_pins(mask, index, n):
    """e_r e_rᵀ for one root pixel per 4-connected component: fixes each component's constant."""
    labels, ncomp = ndi.label(mask)
    first = [index[labels == c][0] for c in range(1, ncomp + 1)]
    first = np.asarray(first, np.int64)
    return sp.csr_matrix((np.ones(first.size), (first, first)), shape=(n, n))


def pair_cut_strength(weights: BilateralWeights, mask) -> np.ndarray:
    """(2, H, W) in [0, 1]: how strongly the reweighting cut each pixel pair (i, j = i + e_u) and
    (i, i + e_v), stored at i.  The pair's weight is w⁺_i + w⁻_j = 1 + w⁺_i - w⁺_j (1 with
    uniform weights, 0 when cut); the strength is 1 minus it, 0 for pairs not inside the mask."""
    mask = np.asarray(mask, bool)
    out = []
    for w, (du, dv) in ((weights.u, (1, 0)), (weights.v, (0, 1))):
        both = pair_links(mask, du, dv)[0]
        out.append(np.where(both, np.clip(shift(w, du, dv) - w, 0.0, 1.0), 0.0))
    return np.stack(out)


def discontinuity_strength(weights: BilateralWeights, mask) -> np.ndarray:
    """Per pixel, how strongly the reweighting cut its stencil, in [0, 1]: the largest
    :func:`pair_cut_strength` of the pairs touching the pixel."""
    mask = np.asarray(mask, bool)
    out = np.zeros(mask.shape)
    for cut, (du, dv) in zip(pair_cut_strength(weights, mask), ((1, 0), (0, 1))):
        out = np.maximum(out, np.maximum(cut, shift(cut, -du, -dv)))
    return np.where(mask, out, 0.0)


class _RefreshedFactorSolver:
    """Solves a sequence of slowly changing SPD systems: conjugate gradients preconditioned by
    the sparse LU factors of an earlier system, refactored (a direct solve) whenever CG needs
    more than ``cg_max_iter`` steps to reach ``cg_tol`` (the early reweighting steps)."""

    def __init__(self, cg_tol, cg_max_iter):
        self.lu, self.tol, self.max_iter = None, cg_tol, cg_max_iter

    def __call__(self, mat, rhs, x0):
        if self.lu is not None and x0 is not None:
            n = rhs.size
            M = spla.LinearOperator((n, n), self.lu.solve)
            z, info = spla.cg(mat, rhs, x0=x0, rtol=self.tol, maxiter=self.max_iter, M=M)
            if info == 0:
                return z
        self.lu = spla.splu(mat, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
        return self.lu.solve(rhs)


def bilateral_solve(
    p,
    q,
    cu,
    cv,
    mask,
    k: float = 2.0,
    max_iter: int = 150,
    tol: float = 1e-4,
    cg_tol: float = 1e-6,
    cg_max_iter: int = 10,
    start=None,
):
    """Iteratively reweighted one-sided least squares (docs/model.md, Baselines: bilateral normal
    integration).  ``p``, ``q``: slopes along u, v (H, W); ``cu``, ``cv``: their scales c (H, W,
    > 0); ``k``: the weight sharpness; ``start``: a first solution (H, W; default: the
    uniform-weight solve).  Stops when the relative change of the energy is below ``tol`` (or
    its absolute change below ``tol``·10⁻¹²·pixels, for fields that integrate exactly).
    Returns (z (H, W), 0 outside the mask; :class:`BilateralWeights`)."""
    mask = np.asarray(mask, bool)
    if k <= 0:
        raise InputError(f"bilateral sharpness k must be > 0, got {k}")
    if max_iter < 1:
        raise InputError(f"bilateral max_iter must be ≥ 1, got {max_iter}")
    h, w = mask.shape
    n = int(mask.sum())
    index = -np.ones((h, w), np.int64)
    index[mask] = np.arange(n)
    p, q, cu, cv = (np.asarray(a, np.float64)[mask] for a in (p, q, cu, cv))
    Dup, Dum, Dvp, Dvm = _difference_operators(mask, index, n)
    # scaled operators A = C D and targets b = C g, one block per one-sided difference
    A = [sp.diags(cu) @ Dup, sp.diags(cu) @ Dum, sp.diags(cv) @ Dvp, sp.diags(cv) @ Dvm]
    b = [cu * p, cu * p, cv * q, cv * q]
    rows_ok = [np.asarray(abs(D).sum(axis=1)).ravel() > 0 for D in (Dup, Dum, Dvp, Dvm)]
    b = [np.where(ok, bi, 0.0) for ok, bi in zip(rows_ok, b)]
    pin = _component_pins(mask, index, n)
    scale = float(np.mean(cu**2 + cv**2))

    def system(wts):
        mat = sum((Ai.T @ sp.diags(wi) @ Ai) for wi, Ai in zip(wts, A)) + scale * pin
        rhs = sum(Ai.T @ (wi * bi) for wi, Ai, bi in zip(wts, A, b))
        return mat.tocsc(), rhs

    def energy(z, wts):
        return float(sum(np.sum(wi * np.square(Ai @ z - bi)) for wi, Ai, bi in zip(wts, A, b)))

    half = [np.full(n, 0.5)] * 4
    mat, rhs = system(half)
    solve = _RefreshedFactorSolver(cg_tol, cg_max_iter)
    z = solve(mat, rhs, None) if start is None else np.asarray(start, np.float64)[mask]
    wts = half
    e = energy(z, wts)
    it = 0
    for it in range(1, max_iter + 1):
        du = bilateral_weights(A[0] @ z, A[1] @ z, k)
        dv = bilateral_weights(A[2] @ z, A[3] @ z, k)
        wts = [du, 1.0 - du, dv, 1.0 - dv]
        mat, rhs = system(wts)
        z = solve(mat, rhs, z)
        e_old, e = e, energy(z, wts)
        if abs(e - e_old) <= tol * max(e_old, 1e-12 * n):  # relative, or an exact field's round-off
            break
    out = np.zeros((h, w))
    out[mask] = z
    wu, wv = np.full((h, w), 0.5), np.full((h, w), 0.5)
    wu[mask], wv[mask] = wts[0], wts[2]
    return out, BilateralWeights(wu, wv, it, e)
