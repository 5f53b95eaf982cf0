"""The structured damped Gauss–Newton step, as an optimistix descent.

Once per accepted LM step (``query``) the undamped JᵀJ is assembled as a 5 × 5 stencil of
F × F blocks (:mod:`.stencils`) plus the global prior rows and the shared variables' blocks
(:mod:`.schur`); each trial step (``step``) adds Marquardt's damping λ·diag(JᵀJ) and solves
by truncated PCG (:mod:`.pcg`), preconditioned by block Jacobi or a multigrid V-cycle.

The descent holds hyperparameters only (the layout, the damping scale, the inner solve's
bounds).  The problem is the solve's ``args``; optimistix hands ``args`` to the solver but not
to its descent, so :meth:`StructuredDescent.bind` gives the descent of one solve, which the
solver builds inside its own ``init`` and ``step`` (:class:`~.lm.StructuredLevenbergMarquardt`).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.flatten_util import ravel_pytree
from jaxtyping import Array

from ...energy import Problem, prior_terms, to_physical
from ..backends import ravel_residuals
from ..multigrid import (
    apply_blocks,
    apply_stencil,
    block_inverse,
    build_hierarchy,
    num_coarse_levels,
    stencil_mask,
    v_cycle,
)
from .layout import (
    PixelLayout,
    differenced_derivative,
    gauss_newton_blocks,
    local_tangent,
    phys_derivative,
    shared_names,
)
from .pcg import pcg
from .schur import MIN_DAMPING, Elimination, damped_dense, local_fields, shared_blocks
from .stencils import data_stencil, prior_stencil

__all__ = ["StructuredDescent", "StructuredState", "split_prior"]


class StructuredState(eqx.Module):
    """What ``query`` assembles at the last accepted point, for the trial steps from it."""

    y: dict
    grad: dict
    stencil: Array  # undamped JᵀJ without global terms, (25, F, F, H, W)
    global_rows: Array  # Jacobian rows of global residuals, (M, F, H, W)
    # the shared variables' block of JᵀJ (G = how many scalars are shared by all pixels):
    coupling: Array  # J_pixᵀ J_g, (G, F, H, W)
    shared_block: Array  # J_gᵀ J_g, (G, G)
    shared_grad: Array  # J_gᵀ r, (G,)


def split_prior(y: dict, problem: Problem):
    """Prior residuals split into local ones (a stencil) and global ones (low rank): (the kind
    of each prior term, fn(y, want_global) → the terms of that kind)."""
    names = tuple(y)
    params0 = to_physical({**problem.init_raw, **y}, problem)
    kinds = tuple(k for k, _ in prior_terms(params0, problem, names))

    def fn(yy, want_global):
        params = to_physical({**problem.init_raw, **yy}, problem)
        return tuple(r for k, r in prior_terms(params, problem, names) if (k == "global") == want_global)

    return kinds, fn


class StructuredDescent(optx.AbstractDescent):
    """The damped Gauss–Newton step of a depth-map problem, solved by preconditioned CG.

    Once per accepted LM step (``query``) the undamped JᵀJ is assembled as a 5 × 5 stencil of
    F × F blocks by probing the matrix-free product T'BᵀHBT' + J_pᵀJ_p with 25 colours; each
    trial step (``step``) adds Marquardt's damping λ·diag(JᵀJ) and runs CG on the stencil,
    preconditioned by block Jacobi or a multigrid V-cycle built from it by Galerkin products.

    Hyperparameters: ``layout`` the free pixel fields (static structure, one per model);
    ``lambda0`` scales the damping (λ = lambda0/step size); ``cg_steps``, ``cg_rtol`` bound the
    inner solve; ``multigrid`` the most coarse levels (0: block Jacobi only).  ``args``: the
    :class:`~sfs_jax.energy.Problem` of the solve it runs in, None until :meth:`bind` gives it
    one (a solver holds the unbound descent, so one solver serves every problem)."""

    layout: PixelLayout
    lambda0: float = 1e-3
    cg_steps: int = eqx.field(static=True, default=30)
    cg_rtol: float = 1e-3
    multigrid: int = eqx.field(static=True, default=6)
    args: Problem | None = None

    def bind(self, args: Problem) -> StructuredDescent:
        """This descent for one solve of the problem ``args`` (optimistix's ``args``)."""
        return dataclasses.replace(self, args=args)

    @property
    def problem(self) -> Problem:
        if self.args is None:
            raise ValueError("StructuredDescent has no problem: a solver binds its args to it (descent.bind(problem))")
        return self.args

    def init(self, y, f_info_struct):
        hw = self.problem.mask.shape
        F = self.layout.num_fields
        dt = jax.tree.leaves(y)[0].dtype
        m = self._num_global(y)
        G = self._num_shared(y)
        return StructuredState(
            y=y,
            grad=jax.tree.map(jnp.zeros_like, y),
            stencil=jnp.zeros((25, F, F) + hw, dt),
            global_rows=jnp.zeros((m, F) + hw, dt),
            coupling=jnp.zeros((G, F) + hw, dt),
            shared_block=jnp.zeros((G, G), dt),
            shared_grad=jnp.zeros((G,), dt),
        )

    def _num_shared(self, y):
        return sum(int(np.size(y[n])) for n in shared_names(self.layout, y))

    def _damped(self, S, lam):
        """S + λ·diag(S) (Marquardt), the diagonal floored where no image constrains a pixel."""
        mask = self.problem.mask
        dt = S.dtype
        F = S.shape[1]
        diag = jnp.moveaxis(jnp.diagonal(S[12], axis1=0, axis2=1), -1, 0)  # (F, H, W)
        scale = jnp.sum(jnp.where(mask, diag, 0.0), axis=(1, 2)) / jnp.maximum(jnp.sum(mask), 1)
        dfloor = jnp.maximum(diag, 1e-4 * scale[:, None, None] + jnp.finfo(dt).tiny ** 0.5)
        damp = (lam + MIN_DAMPING) * dfloor * mask.astype(dt)
        return S.at[12].add(jnp.eye(F, dtype=dt)[:, :, None, None] * damp[None])

    def _num_global(self, y):
        y = {n: y[n] for n in self.layout.names}
        _, fn = split_prior(y, self.problem)
        out = jax.eval_shape(lambda yy: fn(yy, True), y)
        return sum(int(np.prod(o.shape)) for o in out)

    def _tprime(self, y):
        return {n: phys_derivative(n, y[n], self.problem) for n in self.layout.names}

    def query(self, y, f_info, state):
        problem, layout = self.problem, self.layout
        shared = {n: y[n] for n in shared_names(layout, y)}
        if shared:
            # the pixel blocks at the current shared values (held in the template)
            coupling, C, gg = shared_blocks(layout, y, problem)
            problem = eqx.tree_at(lambda p: p.init_raw, problem, {**problem.init_raw, **shared})
            pix = {n: y[n] for n in layout.names}
            st = self.bind(problem).query(pix, f_info, state)
            _, unravel = ravel_pytree(shared)
            return StructuredState(
                y=y,
                grad={**st.grad, **unravel(gg)},
                stencil=st.stencil,
                global_rows=st.global_rows,
                coupling=coupling,
                shared_block=C,
                shared_grad=gg,
            )
        mask = problem.mask
        tprime = self._tprime(y)
        dg_dz = differenced_derivative(y, problem)
        H, b = gauss_newton_blocks(layout, y, problem)
        local = lambda d: local_tangent(layout, d, mask, dg_dz, problem.cuts)  # noqa: E731
        zeros = {n: jnp.zeros_like(y[n]) for n in layout.names}
        local_t = jax.linear_transpose(local, zeros)
        back = local_t(b)[0]
        grad = {n: back[n] * tprime[n] for n in layout.names}
        kinds, pfn = split_prior(y, problem)
        lin_l = lin_lt = None
        if any(k != "global" for k in kinds):
            res_l, lin_l = jax.linearize(lambda yy: pfn(yy, False), y)
            lin_lt = jax.linear_transpose(lin_l, y)
            gl = lin_lt(res_l)[0]
            grad = {n: grad[n] + gl[n] for n in grad}
        m = self._num_global(y)
        rows = state.global_rows
        if m:
            res_g, vjp_g = jax.vjp(lambda yy: ravel_residuals(pfn(yy, True)), y)
            jg = jax.vmap(lambda e: vjp_g(e)[0])(jnp.eye(m, dtype=res_g.dtype))
            rows = jax.vmap(layout.stack)(jg) * mask
            grad = {n: grad[n] + jnp.tensordot(res_g, jg[n], 1) for n in grad}

        S = data_stencil(layout, H, tprime, dg_dz, mask, problem.cuts)
        if lin_l is not None:
            local_kinds = tuple(k for k in kinds if k != "global")
            S = S + prior_stencil(layout, lin_l, local_kinds, y, mask.shape, H.dtype)
        S = S * stencil_mask(mask.astype(H.dtype))
        grad = {n: jnp.where(mask if grad[n].ndim == 2 else mask[..., None], grad[n], 0.0) for n in grad}
        return StructuredState(
            y=y,
            grad=grad,
            stencil=S,
            global_rows=rows,
            coupling=state.coupling,
            shared_block=state.shared_block,
            shared_grad=state.shared_grad,
        )

    def step(self, step_size, state):
        problem, layout = self.problem, self.layout
        y, S = state.y, state.stencil
        mask = problem.mask
        dt = S.dtype
        eps = jnp.finfo(dt).eps
        pred = step_size > eps
        lam = jnp.where(pred, self.lambda0 / jnp.where(pred, step_size, 1.0), 1.0 / eps)
        fmask = mask.astype(dt)
        Sd = self._damped(S, lam)
        rows = state.global_rows
        fields = local_fields(layout, problem)
        elim = None
        if fields is not None:
            # the albedo (and specular map) eliminated per pixel; the global prior rows (the
            # depth gauge) touch the depth alone
            elim = Elimination(Sd, fields, mask)
            Sd, rows = elim.stencil, rows[:, np.asarray(fields[0])]

        def matvec(x):
            out = apply_stencil(Sd, x * fmask)
            if rows.shape[0]:
                out = out + jnp.tensordot(jnp.tensordot(rows, x, axes=3), rows, axes=1)
            return out * fmask

        inv_center = block_inverse(Sd[12], mask)
        if self.multigrid:
            # coarse grids of this trial's own damped operator: a hierarchy built at another
            # (larger) λ over-damps the least observed modes, which CG then leaves unconverged
            hierarchy = build_hierarchy(Sd, mask, num_coarse_levels(mask.shape, self.multigrid), fine_inv=inv_center)

            def precond(r):
                return v_cycle(hierarchy, Sd, inv_center, mask, r) * fmask
        else:

            def precond(r):
                return apply_blocks(inv_center, r) * fmask

        def solve(b):
            """A⁻¹ b for the damped pixel block (truncated CG on the depth's reduced system)."""
            if elim is None:
                return pcg(matvec, b, precond, self.cg_steps, self.cg_rtol)[0]
            xz, _ = pcg(matvec, elim.reduce(b) * fmask, precond, self.cg_steps, self.cg_rtol)
            return elim.back(b, xz) * fmask

        rhs = -layout.stack(state.grad) * fmask
        G = state.shared_block.shape[0]
        if not G:
            return layout.unstack(solve(rhs), y), optx.RESULTS.successful
        # shared variables g by the Schur complement of the pixel block A:
        #   [A B; Bᵀ C] [δp; δg] = -[∇p; ∇g],  (C − BᵀA⁻¹B) δg = −∇g − Bᵀδ0,  δp = δ0 − A⁻¹B δg
        # with δ0 = −A⁻¹∇p; the G + 1 solves by one batched CG
        B = state.coupling
        sol = jax.vmap(solve)(jnp.concatenate([rhs[None], B * fmask], axis=0))
        delta0, X = sol[0], sol[1:]
        Cd = damped_dense(state.shared_block, lam)
        schur = Cd - jnp.tensordot(B, X, axes=((1, 2, 3), (1, 2, 3)))
        schur = 0.5 * (schur + schur.T)
        dg = jnp.linalg.solve(schur, -state.shared_grad - jnp.tensordot(B, delta0, axes=3))
        delta = delta0 - jnp.tensordot(dg, X, axes=1)
        names = shared_names(layout, y)
        _, unravel = ravel_pytree({n: y[n] for n in names})
        return {**layout.unstack(delta, y), **unravel(dg)}, optx.RESULTS.successful
