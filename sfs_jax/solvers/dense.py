"""Levenberg–Marquardt for a handful of parameters (a model ladder's probes: a light radius, a
falloff exponent, a specular strength and shininess shared by every pixel).

The Jacobian J (N × P, P small) comes from P forward-mode JVPs in one batched pass, and each
step solves the Marquardt-damped normal equations

    (JᵀJ + λ·diag(JᵀJ)) δ = −Jᵀr

by :func:`~sfs_jax.model._math.small_inverse`; each step linearises its trial point (P + 1
evaluations of the residuals in one batched JVP), which is the next step's when accepted.  λ is divided by 3 after an accepted step and
multiplied by 4 after a rejected one; the loop stops after a step with
‖δ‖ ≤ atol + rtol·‖x‖ (rms; taken when it lowers the cost), after an accepted step that lowers
the cost by less than rtol·cost, or after ``max_steps`` steps.

One ``lax.while_loop`` over the residual function and its JVP: it traces and lowers in a
fraction of the time an optimistix solve takes (whose descents, searches and adjoint are built
for large problems), which is most of what a probe costs on a small image.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import optimistix as optx

from ..model._math import small_inverse
from .backends import flatten_residuals

__all__ = ["dense_levenberg_marquardt"]


def dense_levenberg_marquardt(
    fn: Callable, x0, args, max_steps: int, rtol: float = 1e-5, atol: float = 1e-7, lambda0: float = 1e-3
):
    """Minimise Σ fn(x, args)² over the pytree ``x`` (few elements) from ``x0``; returns
    (x, number of steps).  Jittable; ``max_steps`` must be static under jit."""
    v0, unravel, flat = flatten_residuals(fn, x0)
    r = lambda v: flat(v, args)  # noqa: E731
    eye = jnp.eye(v0.size, dtype=v0.dtype)

    def linearise(v):
        res, cols = jax.vmap(lambda t: jax.jvp(r, (v,), (t,)), out_axes=(None, 0))(eye)
        return res, cols  # r (N,), Jᵀ (P, N)

    def cond(state):
        step, done = state[-2:]
        return (step < max_steps) & ~done

    def body(state):
        # the trial point is linearised at once: when it is accepted, its residuals and
        # Jacobian are the next step's (one pass of P + 1 evaluations per step)
        v, res, jt, lam, step, _ = state
        cost = jnp.sum(res * res)
        h = jt @ jt.T
        damped = h + lam * jnp.diag(jnp.maximum(jnp.diag(h), jnp.finfo(v.dtype).tiny))
        delta = -small_inverse(damped) @ (jt @ res)
        trial = v + delta
        res_t, jt_t = linearise(trial)
        new_cost = jnp.sum(res_t * res_t)
        accept = jnp.isfinite(new_cost) & (new_cost < cost)
        small_step = optx.rms_norm(delta) <= atol + rtol * optx.rms_norm(v)
        small_gain = (cost - new_cost) <= rtol * cost
        # a rejected step that small: the damping has shrunk it below the tolerance at the minimum
        done = small_step | (accept & small_gain)
        keep = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        return (keep(trial, v), keep(res_t, res), keep(jt_t, jt), keep(lam / 3.0, lam * 4.0), step + 1, done)

    res0, jt0 = linearise(v0)
    lam0 = jnp.asarray(lambda0, v0.dtype)
    state = (v0, res0, jt0, lam0, jnp.asarray(0), jnp.asarray(False))
    v, *_, steps, _ = jax.lax.while_loop(cond, body, state)
    return unravel(v), steps
