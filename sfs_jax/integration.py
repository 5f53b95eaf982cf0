"""Normal integration: a normal map (H, W, 3) to a depth map (H, W).

Gradients from normals (inverting :func:`sfs_jax.model.geometry.normals_from_gradients`):

* orthographic, pixel size s, n ∝ (z_u, z_v, -s):
      z_u = -s·n_x/n_z,   z_v = -s·n_y/n_z
  (depth recovered up to a shift);
* perspective, x = (u-cx)/fx, y = (v-cy)/fy, n ∝ (fx z_u, fy z_v, -(z + x fx z_u + y fy z_v)).
  Dividing by z > 0 and writing a = fx z_u/z, b = fy z_v/z gives n = t·(a, b, -(1 + x a + y b))
  with t = -(n·d), d = (x, y, 1) the ray, so
      ∂log z/∂u = -n_x / (fx·(n·d)),   ∂log z/∂v = -n_y / (fy·(n·d))
  (log-depth recovered up to a shift, depth up to a scale).

The gradient field (p, q) = (∂/∂u, ∂/∂v) is then integrated by least squares:

* :func:`poisson_dct` — the forward-difference least-squares problem on the full rectangle,
  whose normal equations are the Neumann Poisson equation, diagonalised by the DCT-II
  (Simchony, Chellappa & Shao 1990);
* :func:`frankot_chellappa` — projection onto integrable Fourier fields (Frankot & Chellappa
  1988), on the even (mirror) extension so the field is periodic;
* :func:`masked_poisson` — the same forward-difference problem restricted to the pixel pairs
  inside a (non-rectangular) mask: a sparse solve (SciPy) or matrix-free conjugate gradients
  (JAX, jit-able and differentiable);
* :func:`bilateral_integrate_normals` — one-sided differences reweighted where the two
  one-sided slopes disagree, so depth steps stay steps (Cao et al. 2022;
  :mod:`sfs_jax.integration_bilateral`); it returns the weights with the depth.

``poisson_dct``, ``frankot_chellappa`` and ``masked_poisson(solver="cg")`` are pure JAX;
``masked_poisson(solver="spsolve")`` runs in NumPy/SciPy (float64).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.fft as jfft
import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import InputError
from .integration_bilateral import BilateralWeights, bilateral_solve
from .model.camera import pixel_grid
from .model.geometry import shift
from .solvers.multigrid import block_inverse, build_hierarchy, num_coarse_levels, v_cycle

__all__ = [
    "gradients_from_normals",
    "frankot_chellappa",
    "poisson_dct",
    "masked_poisson",
    "integrate_normals",
    "bilateral_integrate_normals",
    "slope_scales",
    "depth_error_after_scale",
    "depth_error_after_shift",
]

METHODS = ("poisson", "fft", "masked_poisson", "bilateral")
#: ``masked_poisson(solver="cg")`` is preconditioned by a multigrid V-cycle on grids whose longer
#: side reaches this, by Jacobi below.  Jacobi-PCG's iterations grow with the side: one solve
#: of a 256² sphere took 1.5 s (0.30 s with the V-cycle), at 512² 10.7 s (1.6 s); the V-cycle
#: added 23 s of compile to the near-light least squares at 256² and 10 s at 512², which a start's
#: solves repay from about 300² on
MULTIGRID_SIDE = 320
#: the multigrid's coarse levels at most, and its CG's iterations at most
MULTIGRID_LEVELS = 6
MULTIGRID_MAXITER = 200


# --------------------------------------------------------------------------- gradients


def _toward_camera(c, eps):
    """c clamped to ≤ -eps: the (negative) denominator n_z or n·d of a camera-facing normal."""
    return jnp.minimum(c, -eps)


def gradients_from_normals(normals, camera, eps: float = 1e-3):
    """(p, q) = (∂z/∂u, ∂z/∂v) (orthographic) or (∂log z/∂u, ∂log z/∂v) (perspective), in pixels.

    The denominator (n_z, or n·d for a pinhole) is clamped to ≤ -``eps`` so grazing or
    back-facing normals give large but finite gradients.
    """
    n = jnp.asarray(normals)
    nx, ny, nz = n[..., 0], n[..., 1], n[..., 2]
    if camera.orthographic:
        den = _toward_camera(nz, eps)
        return -camera.scale * nx / den, -camera.scale * ny / den
    u, v = pixel_grid(n.shape[0], n.shape[1], n.dtype)
    x, y = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    den = _toward_camera(nx * x + ny * y + nz, eps)
    return -nx / (camera.fx * den), -ny / (camera.fy * den)


def slope_scales(normals, camera, eps: float = 1e-3):
    """(c_u, c_v) > 0 with c·(p, q) = -(n_x, n_y): |n_z| / pixel size (orthographic) or
    f·|n·d| (pinhole), the same clamped denominator as :func:`gradients_from_normals`
    (docs/model.md, Baselines: bilateral normal integration)."""
    n = jnp.asarray(normals)
    nx, ny, nz = n[..., 0], n[..., 1], n[..., 2]
    if camera.orthographic:
        c = -_toward_camera(nz, eps) / camera.scale
        return c, c
    u, v = pixel_grid(n.shape[0], n.shape[1], n.dtype)
    x, y = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    c = -_toward_camera(nx * x + ny * y + nz, eps)
    return camera.fx * c, camera.fy * c


# --------------------------------------------------------------------------- rectangle solvers


def _pair_targets(p, q, mask):
    """Targets of the forward differences z[u+1]-z[u] and z[v+1]-z[v]: the mean gradient of the
    two pixels, on pairs whose both pixels lie in ``mask`` (0 elsewhere); also the pair masks."""
    ok_u = mask & shift(mask, 1, 0, False)
    ok_v = mask & shift(mask, 0, 1, False)
    bu = jnp.where(ok_u, 0.5 * (p + shift(p, 1, 0)), 0.0)
    bv = jnp.where(ok_v, 0.5 * (q + shift(q, 0, 1)), 0.0)
    return bu, bv, ok_u, ok_v


def _forward_differences(z, ok_u, ok_v):
    """D z: the forward differences on the pairs inside the mask."""
    return jnp.where(ok_u, shift(z, 1, 0) - z, 0.0), jnp.where(ok_v, shift(z, 0, 1) - z, 0.0)


def _forward_differences_T(ru, rv):
    """Dᵀ r for pair residuals r (zero on pairs outside the mask)."""
    return shift(ru, -1, 0) - ru + shift(rv, 0, -1) - rv


def poisson_dct(p, q):
    """Least-squares integration on the full rectangle (Neumann boundary), by the DCT.

    Minimises Σ (z[v,u+1] - z[v,u] - (p[v,u] + p[v,u+1])/2)² + (the same in v); the normal
    equations DᵀD z = Dᵀb are the Neumann Poisson equation, whose matrix has the DCT-II
    eigenvalues 4 sin²(πk/2W) + 4 sin²(πl/2H).  Returns z (H, W) with zero mean.
    """
    p, q = jnp.asarray(p), jnp.asarray(q)
    h, w = p.shape
    full = jnp.ones((h, w), bool)
    bu, bv, _, _ = _pair_targets(p, q, full)
    rhs = _forward_differences_T(bu, bv)  # Dᵀb
    lam_u = 4.0 * jnp.sin(jnp.pi * jnp.arange(w) / (2 * w)) ** 2
    lam_v = 4.0 * jnp.sin(jnp.pi * jnp.arange(h) / (2 * h)) ** 2
    lam = lam_v[:, None] + lam_u[None, :]
    rhs_hat = jfft.dctn(rhs, type=2, norm="ortho")
    z_hat = jnp.where(lam > 0, rhs_hat / jnp.where(lam > 0, lam, 1.0), 0.0)
    return jfft.idctn(z_hat, type=2, norm="ortho")


def frankot_chellappa(p, q, mask=None):
    """Frankot–Chellappa integration: the integrable field nearest (p, q) in the Fourier basis,
        Z(ω) = -j (ω_u P + ω_v Q) / (ω_u² + ω_v²),
    computed on the even (mirror) extension of the field to 2H × 2W so that it is periodic
    (p is odd under a left-right flip, q under an up-down flip).  Gradients outside ``mask``
    are set to 0.  Returns z (H, W) with zero mean.
    """
    p, q = jnp.asarray(p), jnp.asarray(q)
    if mask is not None:
        p, q = jnp.where(mask, p, 0.0), jnp.where(mask, q, 0.0)
    h, w = p.shape
    pe = jnp.block([[p, -p[:, ::-1]], [p[::-1], -p[::-1, ::-1]]])
    qe = jnp.block([[q, q[:, ::-1]], [-q[::-1], -q[::-1, ::-1]]])
    wu = 2 * jnp.pi * jnp.fft.fftfreq(2 * w)[None, :]
    wv = 2 * jnp.pi * jnp.fft.fftfreq(2 * h)[:, None]
    den = wu**2 + wv**2
    num = -1j * (wu * jnp.fft.fft2(pe) + wv * jnp.fft.fft2(qe))
    z_hat = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)
    return jnp.real(jnp.fft.ifft2(z_hat))[:h, :w]


# --------------------------------------------------------------------------- masked solver


def _component_roots(mask):
    """One pixel per 4-connected component of ``mask`` (its lowest flat index), found by
    propagating the minimum index to neighbours inside the mask until nothing changes."""
    h, w = mask.shape
    none = h * w
    index = jnp.arange(h * w).reshape(h, w)

    def spread(state):
        label, _ = state
        low = label
        for du, dv in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            low = jnp.minimum(low, shift(label, du, dv, none))
        low = jnp.where(mask, low, none)
        return low, jnp.any(low != label)

    label, _ = jax.lax.while_loop(lambda s: s[1], spread, (jnp.where(mask, index, none), jnp.array(True)))
    return mask & (label == index)


def _poisson_stencil(ok_u, ok_v, degree, mask):
    """DᵀD + Σ_c e_c e_cᵀ on the mask as a 5 × 5 stencil (25, 1, 1, H, W), the layout of
    :func:`sfs_jax.solvers.multigrid.apply_stencil` (slot (du + 2) + 5 (dv + 2)): ``degree``
    (each pixel's pair count and its pin, the operator's diagonal) at the centre, −1 towards each
    neighbour it shares a pair with."""
    dt = degree.dtype
    fu, fv = ok_u.astype(dt), ok_v.astype(dt)
    bu, bv = shift(ok_u, -1, 0, False).astype(dt), shift(ok_v, 0, -1, False).astype(dt)
    entries = {(0, 0): degree * mask, (1, 0): -fu, (-1, 0): -bu, (0, 1): -fv, (0, -1): -bv}
    S = jnp.zeros((25, 1, 1) + mask.shape, dt)
    for (du, dv), plane in entries.items():
        S = S.at[(du + 2) + 5 * (dv + 2), 0, 0].set(plane)
    return S


def _multigrid_preconditioner(ok_u, ok_v, degree, mask):
    """r ↦ one multigrid V-cycle of the masked Poisson operator on the mask (identity off it):
    CG's iterations then stay near constant as the grid grows, where Jacobi's grow with its side."""
    S = _poisson_stencil(ok_u, ok_v, degree, mask)
    inv = block_inverse(S[12], mask)
    hierarchy = build_hierarchy(S, mask, num_coarse_levels(mask.shape, MULTIGRID_LEVELS), fine_inv=inv)
    return lambda r: jnp.where(mask, v_cycle(hierarchy, S, inv, mask, r[None])[0], r)


def _masked_cg(p, q, mask, tol, maxiter, multigrid=None):
    """Matrix-free conjugate gradients on (DᵀD + Σ_c e_c e_cᵀ) z = Dᵀb over the mask: one root
    pixel e_c per connected component is pinned to 0 (the same system as the sparse solve), so
    the matrix is positive definite and its implicit derivative (the transposed solve) exists.
    Pixels outside the mask carry the identity.  Preconditioned by a multigrid V-cycle where the
    grid's longer side reaches :data:`MULTIGRID_SIDE` (``multigrid=None``), by Jacobi below it."""
    bu, bv, ok_u, ok_v = _pair_targets(p, q, mask)
    rhs = _forward_differences_T(bu, bv)
    pinned = (_component_roots(mask) | ~mask).astype(p.dtype)

    def normal_matrix(z):
        return _forward_differences_T(*_forward_differences(z, ok_u, ok_v)) + pinned * z

    degree = ok_u.astype(p.dtype) + shift(ok_u, -1, 0, False) + ok_v + shift(ok_v, 0, -1, False) + pinned
    if max(mask.shape) >= MULTIGRID_SIDE if multigrid is None else multigrid:
        precond = _multigrid_preconditioner(ok_u, ok_v, degree, mask)
        # a tolerance the working precision can reach: CG would otherwise run all its iterations
        tol, maxiter = max(tol, 10 * float(jnp.finfo(p.dtype).eps)), min(maxiter, MULTIGRID_MAXITER)
    else:
        precond = lambda r: r / degree  # noqa: E731
    z, _ = jax.scipy.sparse.linalg.cg(normal_matrix, rhs, tol=tol, maxiter=maxiter, M=precond)
    return jnp.where(mask, z, 0.0)


def _masked_spsolve(p, q, mask):
    """Sparse direct solve of the masked least-squares problem (SciPy, float64), pinning one
    pixel per connected component to 0 (adding e_i e_iᵀ to DᵀD leaves Dᵀb's solution intact)."""

    p, q, mask = (np.asarray(a) for a in (p, q, mask))
    p, q = p.astype(np.float64), q.astype(np.float64)
    mask = mask.astype(bool)
    h, w = mask.shape
    index = -np.ones((h, w), np.int64)
    n = int(mask.sum())
    index[mask] = np.arange(n)
    rows, cols, vals, b = [], [], [], []
    m = 0
    for du, dv, g in ((1, 0, p), (0, 1, q)):
        ok = mask[: h - dv, : w - du] & mask[dv:, du:]
        i0, i1 = index[: h - dv, : w - du][ok], index[dv:, du:][ok]
        k = np.arange(m, m + i0.size)
        rows += [k, k]
        cols += [i0, i1]
        vals += [-np.ones(i0.size), np.ones(i0.size)]
        b.append(0.5 * (g[: h - dv, : w - du][ok] + g[dv:, du:][ok]))
        m += i0.size
    D = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m, n))
    b = np.concatenate(b)
    labels, ncomp = ndi.label(mask)
    first = np.array([index[labels == c][0] for c in range(1, ncomp + 1)], np.int64) if ncomp else np.zeros(0, np.int64)
    pin = sp.csr_matrix((np.ones(first.size), (first, first)), shape=(n, n))
    A = (D.T @ D + pin).tocsc()
    z = np.zeros((h, w))
    z[mask] = spla.spsolve(A, D.T @ b)
    return z


def masked_poisson(
    p, q, mask, solver: str = "spsolve", tol: float = 1e-10, maxiter: int | None = None, multigrid: bool | None = None
):
    """Least-squares integration restricted to ``mask``: minimise, over the pixel pairs whose
    both pixels are in the mask, Σ (z_j - z_i - (g_i + g_j)/2)² (g = p along u, q along v).

    ``solver="spsolve"``: SciPy sparse direct solve (NumPy in and out, float64).
    ``solver="cg"``: matrix-free preconditioned conjugate gradients in JAX (jit-able,
    differentiable); ``maxiter`` defaults to 20·(H + W); ``multigrid`` a V-cycle preconditioner
    (True), Jacobi (False) or by the grid's size (None, :data:`MULTIGRID_SIDE`).
    Both pin one pixel per 4-connected component to 0 (each component's constant is free).
    Returns z (H, W), 0 outside the mask.
    With a full mask this is exactly the problem :func:`poisson_dct` solves.
    """
    if solver == "spsolve":
        return _masked_spsolve(p, q, mask)
    if solver == "cg":
        p, q = jnp.asarray(p), jnp.asarray(q)
        maxiter = 20 * sum(p.shape) if maxiter is None else maxiter
        return _masked_cg(p, q, jnp.asarray(mask, bool), tol, maxiter, multigrid)
    raise InputError(f"masked_poisson solver must be 'spsolve' or 'cg', got {solver!r}")


# --------------------------------------------------------------------------- normals → depth


def _masked_median(x, mask):
    return jnp.nanmedian(jnp.where(mask, x, jnp.nan))


def _checked_inputs(normals, mask):
    normals = jnp.asarray(normals)
    if normals.ndim != 3 or normals.shape[-1] != 3:
        raise InputError(f"normals must be (H, W, 3), got shape {normals.shape}")
    mask = jnp.asarray(mask, bool) if mask is not None else jnp.ones(normals.shape[:2], bool)
    if mask.shape != normals.shape[:2]:
        raise InputError(f"mask shape {mask.shape} differs from the normal map's {normals.shape[:2]}")
    return normals, mask


def _depth_from_solution(s, mask, camera, median_depth):
    """z from the integrated field s: z = s (orthographic) or exp(s) (pinhole), its median over
    the mask set to ``median_depth``; pixels outside the mask get that median."""
    if camera.orthographic:
        z = s - _masked_median(s, mask) + (0.0 if median_depth is None else median_depth)
    else:
        z = jnp.exp(s - jnp.max(jnp.where(mask, s, -jnp.inf)))  # ≤ 1: no overflow
        z = z * ((1.0 if median_depth is None else median_depth) / _masked_median(z, mask))
    fill = _masked_median(z, mask)
    return jnp.where(mask, z, fill)


def bilateral_integrate_normals(
    normals, mask, camera, median_depth=None, k: float = 2.0, max_iter: int = 150, tol: float = 1e-4, eps: float = 1e-3
) -> tuple[jnp.ndarray, BilateralWeights]:
    """Depth (H, W) and the bilateral weights from unit normals (H, W, 3) facing the camera:
    :func:`sfs_jax.integration_bilateral.bilateral_solve` on the slopes of
    :func:`gradients_from_normals` scaled by :func:`slope_scales` (docs/model.md, Baselines:
    bilateral normal integration).  Depth as in :func:`integrate_normals`; ``k`` the weights'
    sharpness, ``max_iter`` and ``tol`` the reweighting's limit and relative energy change."""
    normals, mask = _checked_inputs(normals, mask)
    p, q = gradients_from_normals(normals, camera, eps)
    cu, cv = slope_scales(normals, camera, eps)
    s, weights = bilateral_solve(p, q, cu, cv, np.asarray(mask), k=k, max_iter=max_iter, tol=tol)
    return _depth_from_solution(jnp.asarray(s, normals.dtype), mask, camera, median_depth), weights


def integrate_normals(
    normals, mask, camera, method: str = "poisson", median_depth=None, solver: str = "spsolve", eps: float = 1e-3
):
    """Depth (H, W) from unit normals (H, W, 3) facing the camera.

    Orthographic cameras: z is integrated directly (up to a shift); the median of z over the
    mask is set to ``median_depth`` (default 0).  Pinhole cameras: log z is integrated (up to a
    shift, i.e. depth up to a scale); the median depth over the mask is set to ``median_depth``
    (default 1).  ``method``: ``"poisson"`` (:func:`poisson_dct`, full rectangle),
    ``"fft"`` (:func:`frankot_chellappa`), ``"masked_poisson"`` (:func:`masked_poisson` with
    ``solver``) or ``"bilateral"`` (:func:`bilateral_integrate_normals`, its weights dropped).
    Gradients outside the mask are set to 0 before the rectangle solvers; pixels outside the
    mask get the median value.
    """
    normals, mask = _checked_inputs(normals, mask)
    if method not in METHODS:
        raise InputError(f"integration method must be one of {METHODS}, got {method!r}")
    if method == "bilateral":
        return bilateral_integrate_normals(normals, mask, camera, median_depth, eps=eps)[0]
    p, q = gradients_from_normals(normals, camera, eps)
    p, q = jnp.where(mask, p, 0.0), jnp.where(mask, q, 0.0)
    if method == "poisson":
        s = poisson_dct(p, q)
    elif method == "fft":
        s = frankot_chellappa(p, q)
    else:
        s = jnp.asarray(masked_poisson(p, q, mask, solver=solver), normals.dtype)
    return _depth_from_solution(s, mask, camera, median_depth)


# --------------------------------------------------------------------------- errors


def _error(residual, metric):
    if metric == "mae":
        return float(np.mean(np.abs(residual)))
    if metric == "rmse":
        return float(np.sqrt(np.mean(residual**2)))
    raise InputError(f"metric must be 'mae' or 'rmse', got {metric!r}")


def depth_error_after_scale(pred, gt, mask, metric: str = "mae"):
    """Error of depth known up to scale: pred is scaled by s = median(gt/pred) over the mask,
    then the mean absolute error (or RMSE) of s·pred - gt over the mask, in gt's units."""
    pred, gt, mask = np.asarray(pred, np.float64), np.asarray(gt, np.float64), np.asarray(mask, bool)
    s = np.median(gt[mask] / pred[mask])
    return _error(s * pred[mask] - gt[mask], metric)


def depth_error_after_shift(pred, gt, mask, metric: str = "mae"):
    """Error of depth known up to a shift: pred + median(gt - pred) against gt, over the mask."""
    pred, gt, mask = np.asarray(pred, np.float64), np.asarray(gt, np.float64), np.asarray(mask, bool)
    t = np.median(gt[mask] - pred[mask])
    return _error(pred[mask] + t - gt[mask], metric)
