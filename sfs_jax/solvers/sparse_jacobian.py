"""The exact sparse Jacobian of a depth-map fit, by JAX forward mode and graph colouring, and
scipy's trust-region reflective least squares on it.

Every residual of :func:`sfs_jax.energy.residuals` at pixel i = (v, u) depends on the pixel
fields only inside the 3 × 3 neighbourhood of i: a data residual on the depth at i and its four
neighbours (the differences of :func:`~sfs_jax.model.geometry.depth_gradients`) and on albedo and
specularity at i; a smoothness residual on the edge's two end pixels (its field and, through
d_ji, their depths); a depth-prior residual on pixel i alone.  So columns are coloured

    colour(f, v, u) = 9·f + 3·(v mod 3) + (u mod 3)        (f: pixel-field channel)

and two columns of one colour are ≥ 3 pixels apart in u or v: no row touches both.  Each global
variable (shininess, light parameters, a scalar specular …) has a colour of its own (a dense
column).  One batch of ``9·F + G`` Jacobian–vector products (``jax.linearize`` vmapped over the
colour indicators) gives the compressed Jacobian J·E, and entry J[r, j] is the compressed entry
of row r at column j's colour.

The sparsity pattern is found once, by reading the compressed Jacobian at the start and at two
random perturbations of it through the 3 × 3 neighbourhood of every row, *aggregated over all
pixels and images*: for residual array a, trailing (colour) channel c, field channel f and offset
o, the offset is in the pattern if ∂r_a[·, i, c]/∂x_f[i + o] ≠ 0 at any pixel of any probe.  That
tells structural zeros (albedo of a neighbour, the other colour channels, diagonal neighbours)
from the ones a clamp produces at a few pixels (a shadowed max(n·l, 0)), since some other
pixel is lit; the random probes also break coincidences of the start (a uniform albedo makes
the prior's depth derivative vanish everywhere).  Rows carry entries where energy.py makes them
non-zero by construction: data rows where ``weights > 0``, prior rows inside the mask.  Rows of
*global* residuals (the orthographic depth gauge: one row touching every depth) would spoil the
colouring; they are dense rows computed in reverse mode.  The result is checked once against a
plain JVP (``jac·ξ = jvp(fun, ξ)`` for random ξ), so a residual of longer reach raises instead of
giving a wrong Jacobian.

scipy's ``jac_sparsity`` only shapes *finite-difference* Jacobians (it is ignored when ``jac``
is a callable, as here); :attr:`SparseJacobian.sparsity` holds the pattern in that format for
anyone who wants to compare against ``jac="2-point"``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from ..energy import Problem, residuals
from .backends import flatten_residuals

__all__ = ["NEIGHBOURHOOD", "SparseJacobian", "scipy_least_squares"]

#: the 3 × 3 neighbourhood offsets (dv, du) a residual of pixel i may reach
NEIGHBOURHOOD = [(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1)]


def _column_layout(free0: dict, hw):
    """Columns of the raveled variables: (pixel_col (F, H, W) column index of each pixel-field
    channel and pixel, global_cols (G,) column indices of the global variables, colour (N,))."""
    h, w = hw
    pix, glob, colour = [], [], []
    start = 0
    f = 0
    for leaf in jax.tree.leaves(free0):
        n = int(np.prod(leaf.shape))
        idx = np.arange(start, start + n)
        if tuple(leaf.shape[:2]) == (h, w):
            c = n // (h * w)
            idx = idx.reshape(h, w, c)
            v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
            for k in range(c):
                pix.append(idx[..., k])
                colour.append((idx[..., k].ravel(), (9 * f + 3 * (v % 3) + u % 3).ravel()))
                f += 1
        else:
            glob.append(idx)
        start += n
    pixel_col = np.stack(pix) if pix else np.zeros((0, h, w), np.int64)
    global_cols = np.concatenate(glob) if glob else np.zeros(0, np.int64)
    col_colour = np.empty(start, np.int64)
    for idx, c in colour:
        col_colour[idx] = c
    col_colour[global_cols] = 9 * f + np.arange(global_cols.size)
    return pixel_col, global_cols, col_colour


def _row_layout(problem: Problem, free0: dict):
    """Per residual array: (offset, shape, spatial axis p or None).  The data residuals are
    (K, H, W[, C]) (p = 1), priors (H, W[, C]) (p = 0), anything else a global residual."""
    hw = tuple(problem.mask.shape)
    shapes = [r.shape for r in jax.eval_shape(residuals, free0, problem)]
    out, off = [], 0
    for a, s in enumerate(shapes):
        p = 1 if a == 0 else 0
        spatial = len(s) >= p + 2 and tuple(s[p : p + 2]) == hw
        out.append((off, tuple(s), p if spatial else None))
        off += int(np.prod(s))
    return out, off


class SparseJacobian:
    """The exact sparse Jacobian of the flattened residuals of ``problem`` in the variables
    ``free0`` (a dict like :func:`~sfs_jax.energy.residuals` takes), as a ``scipy.sparse``
    CSR matrix: ``jac(x)``.  ``fun(x)`` is the residual vector (float64 NumPy, as scipy wants),
    ``x0`` the start, ``unravel`` maps a vector back to the dict, ``sparsity`` the pattern.

    ``probes`` random perturbations of x0 (relative size ``probe_scale``) find the pattern;
    ``check`` compares jac(x)·ξ with a JVP and raises ``ValueError`` if they differ."""

    def __init__(
        self,
        free0: dict,
        problem: Problem,
        probes: int = 2,
        probe_scale: float = 1e-2,
        seed: int = 0,
        check: bool = True,
    ):
        x0, unravel, fun = flatten_residuals(residuals, free0)
        self.x0, self.unravel, self.problem = x0, unravel, problem
        self.dtype = x0.dtype
        hw = tuple(problem.mask.shape)
        pixel_col, global_cols, col_colour = _column_layout(free0, hw)
        n_fields, n_colours = pixel_col.shape[0], 9 * pixel_col.shape[0] + global_cols.size
        layout, m = _row_layout(problem, free0)
        self.shape = (m, x0.size)
        dense_rows = np.concatenate(
            [np.arange(o, o + int(np.prod(s))) for o, s, p in layout if p is None] or [np.zeros(0, np.int64)]
        )

        @eqx.filter_jit
        def compressed(x, problem, col_colour):
            """(J·E (colours, M), dense rows J[rows] (R, N)); E the colour indicators."""
            r, lin = jax.linearize(lambda xx: fun(xx, problem), x)
            indicators = (col_colour[None, :] == jnp.arange(n_colours)[:, None]).astype(x.dtype)
            jc = jax.vmap(lin)(indicators)
            if dense_rows.size == 0:
                return jc, jnp.zeros((0, x.size), x.dtype)
            _, vjp = jax.vjp(lambda xx: fun(xx, problem), x)
            cot = jnp.zeros((dense_rows.size, r.size), r.dtype).at[np.arange(dense_rows.size), dense_rows].set(1.0)
            return jc, jax.vmap(lambda e: vjp(e)[0])(cot)

        self._fun = eqx.filter_jit(fun)
        self._compressed = lambda x: compressed(x, problem, jnp.asarray(col_colour))

        # ---- the pattern: offsets and global columns seen anywhere, rows alive by construction
        rng = np.random.default_rng(seed)
        points = [x0] + [
            x0 + jnp.asarray(probe_scale * (1.0 + np.abs(np.asarray(x0))) * rng.standard_normal(x0.size), self.dtype)
            for _ in range(probes)
        ]
        jcs = [np.asarray(self._compressed(p)[0]) for p in points]
        mask = np.asarray(problem.mask, bool)
        h, w = hw
        rows, cols, src = [], [], []
        for a, (off, s, p) in enumerate(layout):
            if p is None:
                continue
            lead, trail = int(np.prod(s[:p])), int(np.prod(s[p + 2 :]))
            ridx = off + np.arange(lead * h * w * trail).reshape(lead, h, w, trail)
            blocks = [jc[:, off : off + ridx.size].reshape(n_colours, lead, h, w, trail) for jc in jcs]
            if a == 0:
                alive = np.asarray(problem.weights).reshape(lead, h, w) > 0
            else:
                alive = np.broadcast_to(mask, (lead, h, w))
            vv, uu = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
            for f in range(n_fields):
                for dv, du in NEIGHBOURHOOD:
                    tv, tu = vv + dv, uu + du
                    inside = (tv >= 0) & (tv < h) & (tu >= 0) & (tu < w)
                    colour = 9 * f + 3 * (tv % 3) + tu % 3  # (H, W)
                    for c in range(trail):
                        seen = any(
                            np.any(np.take_along_axis(b[:, :, :, :, c], colour[None, None], 0)[0][:, inside] != 0)
                            for b in blocks
                        )
                        if not seen:
                            continue
                        keep = alive & inside[None]
                        li, vi, ui = np.nonzero(keep)
                        rows.append(ridx[li, vi, ui, c])
                        cols.append(pixel_col[f, tv[vi, ui], tu[vi, ui]])
                        src.append(colour[vi, ui] * m + ridx[li, vi, ui, c])
            for g, col in enumerate(global_cols):
                k = 9 * n_fields + g
                for c in range(trail):
                    seen = np.zeros(lead, bool)
                    for b in blocks:
                        seen |= np.any(b[k, :, :, :, c] != 0, axis=(1, 2))
                    li, vi, ui = np.nonzero(alive & seen[:, None, None])
                    rows.append(ridx[li, vi, ui, c])
                    cols.append(np.full(li.size, col))
                    src.append(k * m + ridx[li, vi, ui, c])
        nc = n_colours * m
        for i, r in enumerate(dense_rows):
            rows.append(np.full(x0.size, r))
            cols.append(np.arange(x0.size))
            src.append(nc + i * x0.size + np.arange(x0.size))
        rows, cols, src = (
            np.concatenate(z).astype(np.int64) if z else np.zeros(0, np.int64) for z in (rows, cols, src)
        )
        order = np.lexsort((cols, rows))
        rows, cols, src = rows[order], cols[order], src[order]
        sparse = src < nc
        pairs = rows[sparse] * n_colours + src[sparse] // m
        if np.unique(pairs).size != pairs.size:
            raise AssertionError("colouring is not valid for the pattern: two columns of one colour share a row")
        self._indices = cols.astype(np.int32)
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=m))]).astype(np.int32)
        self._src = jnp.asarray(src)
        self.sparsity = sp.csr_matrix((np.ones(rows.size, np.int8), self._indices, self._indptr), shape=self.shape)

        self._gather = jax.jit(lambda jc, jd, src: jnp.concatenate([jnp.ravel(jc), jnp.ravel(jd)])[src])
        if check:
            self._check(points[-1], rng)

    @property
    def nnz(self) -> int:
        return int(self._indices.size)

    def fun(self, x) -> np.ndarray:
        """Residual vector r(x), float64."""
        return np.asarray(self._fun(jnp.asarray(x, self.dtype), self.problem), np.float64)

    def jac(self, x) -> sp.csr_matrix:
        """J(x) as a CSR matrix with the fixed pattern :attr:`sparsity`."""
        jc, jd = self._compressed(jnp.asarray(x, self.dtype))
        data = np.asarray(self._gather(jc, jd, self._src), np.float64)
        return sp.csr_matrix((data, self._indices, self._indptr), shape=self.shape)

    def _check(self, x, rng):
        """jac(x)·ξ must equal the JVP J(x)·ξ, else some residual reaches beyond the stencil."""
        xi = rng.standard_normal(self.shape[1])
        _, ref = jax.jvp(
            lambda xx: self._fun(xx, self.problem), (jnp.asarray(x, self.dtype),), (jnp.asarray(xi, self.dtype),)
        )
        ref = np.asarray(ref, np.float64)
        got = self.jac(x) @ xi
        tol = np.sqrt(np.finfo(self.dtype).eps) * max(np.max(np.abs(ref)), np.finfo(self.dtype).tiny)
        err = np.max(np.abs(got - ref)) if ref.size else 0.0
        if not err <= tol:
            raise ValueError(
                f"the coloured sparse Jacobian differs from a JVP by {err:.3g} (> {tol:.3g}): some "
                "residual depends on pixels beyond the 3x3 neighbourhood or on a global sum; "
                "use another fit.solver"
            )


def scipy_least_squares(free0: dict, problem: Problem, max_steps: int, rtol: float):
    """Minimise Σ r² over ``free0`` with ``scipy.optimize.least_squares`` (TRF, Jacobian
    scaling ``x_scale="jac"``, LSMR trust-region subproblems) and the exact sparse Jacobian.

    ``ftol = xtol = rtol``; ``max_nfev = max_steps + 1`` (one residual evaluation per trial
    step, accepted or not, plus the start — what optimistix counts as ``max_steps``).
    Returns (value like ``free0``, residual evaluations, ``"successful"`` or scipy's message)."""
    J = SparseJacobian(free0, problem)
    res = least_squares(
        J.fun,
        np.asarray(J.x0, np.float64),
        jac=J.jac,
        method="trf",
        x_scale="jac",
        tr_solver="lsmr",
        ftol=rtol,
        xtol=rtol,
        max_nfev=max_steps + 1,
    )
    value = J.unravel(jnp.asarray(res.x, J.dtype))
    return value, int(res.nfev), "successful" if res.success else str(res.message)
