"""Preconditioned conjugate gradients on pytrees, truncated: the inner solve of the
structured LM step."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from equinox.internal import ω

__all__ = ["pcg", "tree_dot"]


def tree_dot(a, b):
    """Σ over the leaves of the pytrees ``a`` and ``b`` of the elementwise products."""
    return sum(jnp.sum(x * y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def pcg(matvec: Callable, b, precond: Callable, max_steps: int, rtol: float):
    """Preconditioned conjugate gradients on pytrees, stopping at ‖r‖ ≤ rtol‖b‖, after
    ``max_steps`` or at a breakdown (pᵀAp ≤ 0), whichever comes first — never NaN: a
    truncated solve is still a descent direction for LM.  Returns (x, steps).

    The preconditioner (a V-cycle, most of the program) is applied at the top of the loop body
    only, so the compiled program holds one copy of it (not a second one for z₀ = M⁻¹b); the
    first pass takes β = 0, the arithmetic of the textbook loop."""
    x0 = jax.tree.map(jnp.zeros_like, b)
    bnorm2 = tree_dot(b, b)

    def cond(c):
        x, r, p, rz, k, done = c
        return (k < max_steps) & ~done

    def body(c):
        x, r, p, rz, k, done = c
        zz = precond(r)
        rz_new = tree_dot(r, zz)
        beta = jnp.where((k > 0) & (rz > 0), rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        p = (zz**ω + beta * p**ω).ω
        Ap = matvec(p)
        pAp = tree_dot(p, Ap)
        ok = (pAp > 0) & jnp.isfinite(pAp)
        alpha = jnp.where(ok, rz_new / jnp.where(ok, pAp, 1.0), 0.0)
        x = (x**ω + alpha * p**ω).ω
        r = (r**ω - alpha * Ap**ω).ω
        done = ~ok | (tree_dot(r, r) <= rtol**2 * bnorm2)
        return x, r, p, rz_new, k + 1, done

    init = (x0, b, x0, jnp.zeros_like(bnorm2), jnp.array(0), bnorm2 == 0)
    x, *_, k, _ = jax.lax.while_loop(cond, body, init)
    return x, k
