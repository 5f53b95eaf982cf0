"""Numerically safe elementary functions.

Every function here has finite values *and* finite derivatives (of first and second order)
everywhere, including the places where the textbook form is singular (zero-length vectors,
``sqrt(0)``, ``asin(±1)``, ``0**e``).  They use the "double ``where``" idiom: the unsafe branch
is evaluated on a harmless substitute input so that its (discarded) gradient is never NaN.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = [
    "dot",
    "safe_norm",
    "safe_normalize",
    "safe_sqrt",
    "safe_asin",
    "safe_acos",
    "safe_pow",
    "smoothstep",
    "eps_for",
]


def eps_for(x) -> float:
    """A small length below which a vector counts as zero, for the dtype of ``x``."""
    return 1e-12 if jnp.asarray(x).dtype == jnp.float64 else 1e-20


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
