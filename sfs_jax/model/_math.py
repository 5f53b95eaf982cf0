"""Numerically safe elementary functions.

Every function here has finite values *and* finite derivatives (of first and second order)
everywhere, including the places where the textbook form is singular (zero-length vectors,
``sqrt(0)``, ``asin(±1)``, ``0**e``).  They use the "double ``where``" idiom: the unsafe branch
is evaluated on a harmless substitute input so that its (discarded) gradient is never NaN.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = [
    "divisor_floor",
    "dot",
    "safe_norm",
    "safe_normalize",
    "safe_sqrt",
    "safe_asin",
    "safe_acos",
    "safe_pow",
    "smoothstep",
    "eps_for",
    "small_inverse",
    "det3",
]


def eps_for(x) -> float:
    """A small length below which a vector counts as zero, for the dtype of ``x``."""
    return 1e-12 if jnp.asarray(x).dtype == jnp.float64 else 1e-20


def divisor_floor(x) -> float:
    """The smallest magnitude a divisor is let reach, for the dtype of ``x``: 1e-12 in float64,
    1e-15 in float32, where the derivative of y/d (−y/d², up to 1e30·y) still fits the range
    (float32's zero length 1e-20 gives 1e40: inf, then 0·inf = NaN)."""
    return 1e-12 if jnp.asarray(x).dtype == jnp.float64 else 1e-15


def dot(a, b, keepdims: bool = False):
    """Inner product over the last axis."""
    return jnp.sum(a * b, axis=-1, keepdims=keepdims)


def safe_norm(v, keepdims: bool = False):
    """|v| over the last axis, with gradient 0 (not NaN) at v = 0."""
    sq = dot(v, v, keepdims=keepdims)
    tiny = eps_for(v)
    ok = sq > tiny
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def safe_normalize(v, fallback=None):
    """v/|v| over the last axis; zero-length vectors map to ``fallback`` (default: zero)."""
    sq = dot(v, v, keepdims=True)
    ok = sq > eps_for(v)
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    out = v * inv
    if fallback is not None:
        out = jnp.where(ok, out, jnp.broadcast_to(jnp.asarray(fallback, v.dtype), v.shape))
    return out


def safe_sqrt(x):
    """sqrt(max(x, 0)) with a finite derivative at 0 (the one-sided limit is replaced by 0)."""
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def safe_asin(x):
    """asin(clip(x, -1, 1)); derivative finite at ±1."""
    lim = 1.0 - (1e-7 if jnp.asarray(x).dtype == jnp.float32 else 1e-15)
    xc = jnp.clip(x, -lim, lim)
    inside = jnp.abs(x) < lim
    return jnp.where(inside, jnp.arcsin(xc), jnp.sign(x) * jnp.pi / 2)


def safe_acos(x):
    """acos(clip(x, -1, 1)); derivative finite at ±1."""
    return jnp.pi / 2 - safe_asin(x)


def safe_pow(x, e):
    """max(x, 0) ** e with finite derivatives at x = 0 for any e >= 0 (0**0 = 1)."""
    pos = x > 0
    xs = jnp.where(pos, x, 1.0)
    return jnp.where(pos, xs**e, jnp.where(e == 0, 1.0, 0.0))


def smoothstep(edge0, edge1, x):
    """Hermite smoothstep: 0 below edge0, 1 above edge1, C1 in between."""
    t = jnp.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


# --------------------------------------------------------------------------- small matrices
#
# Batches of tiny matrices (a 3 × 3 per pixel, an F × F block per pixel) are inverted by
# unrolled elementwise arithmetic, not by ``jnp.linalg``: XLA:CPU runs a batched LAPACK LU
# (``jnp.linalg.inv``/``solve``/``det``) as a custom call that splits its batch over the
# intra-op thread pool and blocks until the pieces finish.  Two such calls running at once
# occupy every worker of a 2-core machine's pool, each waiting on pieces that no free worker
# will run: the program deadlocks (all threads asleep, no error).  Measured: the UW grey
# sphere's full-resolution Blinn–Phong stage hung at a random LM step once the multigrid
# hierarchy's per-level block inverses became independent of each other.


def small_inverse(M):
    """Inverse of each symmetric positive definite matrix in ``M`` (..., F, F), F small and
    static: Gauss–Jordan elimination without pivoting, unrolled (stable for SPD matrices and
    unchanged by a diagonal rescaling of the unknowns)."""
    F = M.shape[-1]
    a = [[M[..., i, j] for j in range(F)] for i in range(F)]
    one, zero = jnp.ones_like(a[0][0]), jnp.zeros_like(a[0][0])
    inv = [[one if i == j else zero for j in range(F)] for i in range(F)]
    for k in range(F):
        p = 1.0 / a[k][k]
        a[k] = [x * p for x in a[k]]
        inv[k] = [x * p for x in inv[k]]
        for i in range(F):
            if i != k:
                f = a[i][k]
                a[i] = [x - f * y for x, y in zip(a[i], a[k])]
                inv[i] = [x - f * y for x, y in zip(inv[i], inv[k])]
    return jnp.stack([jnp.stack(row, axis=-1) for row in inv], axis=-2)


def det3(M):
    """Determinant of each 3 × 3 matrix in ``M`` (..., 3, 3), by cofactors along the first row."""
    a = lambda i, j: M[..., i, j]  # noqa: E731
    return (
        a(0, 0) * (a(1, 1) * a(2, 2) - a(1, 2) * a(2, 1))
        - a(0, 1) * (a(1, 0) * a(2, 2) - a(1, 2) * a(2, 0))
        + a(0, 2) * (a(1, 0) * a(2, 1) - a(1, 1) * a(2, 0))
    )
