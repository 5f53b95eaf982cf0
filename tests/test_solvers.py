"""Solvers on the fit energy: the coloured sparse Jacobian against a dense ``jacfwd``, the
structured LM's assembled normal operator and gradient against the generic (``linearize``)
path, and every ``fit.solver`` on one tiny noise-free scene."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from jax.flatten_util import ravel_pytree
from jax.test_util import check_grads

from sfs_jax.config import SOLVERS, config_from_dict
from sfs_jax.energy import LossWeights, residuals
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.metrics import metrics
from sfs_jax.fitting.problem import as_dtype, build_problem
from sfs_jax.fitting.start import truth_start
from sfs_jax.model.camera import OrthographicCamera
from sfs_jax.model.geometry import normals_from_depth, shift
from sfs_jax.solvers import (
    StepPrinter,
    StructuredLevenbergMarquardt,
    clear_compiled,
    compiled_solve,
    flatten_residuals,
    num_compiled,
    program_key,
    solve_least_squares,
)
from sfs_jax.solvers import sparse_jacobian as SJ
from sfs_jax.solvers.multigrid import OFFSETS, apply_stencil, block_inverse, shift_plane
from sfs_jax.solvers.structured import MIN_DAMPING, PixelLayout, StructuredDescent, local_fields
from sfs_jax.synthetic import make_scene

SIZE = 16


def _scene(camera: str, channels=None, reflectance="lambert"):
    if camera == "orthographic":
        # directional lights: the depth gauge is a global residual (one row over all depths)
        cam = OrthographicCamera(2.6 / SIZE, (SIZE - 1) / 2, (SIZE - 1) / 2)
        return make_scene(
            "sphere",
            size=SIZE,
            num_lights=4,
            light_type="directional",
            camera=cam,
            albedo="blobs",
            channels=channels,
            reflectance=reflectance,
        )
    return make_scene("sphere", size=SIZE, num_lights=4, albedo="blobs", channels=channels, reflectance=reflectance)


def _problem(scene, names, lambda_albedo=0.0, reflectance="lambert", dtype=jnp.float64):
    """The problem ``fit_scene`` builds (truth as the template), with an albedo prior."""
    cfg = config_from_dict(
        {
            "fit": {"init": "truth", "dtype": "float64" if dtype == jnp.float64 else "float32"},
            "model": {"reflectance": reflectance},
        }
    )
    template = truth_start(scene, cfg)
    template = as_dtype(template, dtype)
    problem = build_problem(scene, cfg, template, names)
    return eqx.tree_at(lambda p: p.loss, problem, LossWeights(lambda_albedo=lambda_albedo))


def _perturbed(problem, names, seed=0):
    """Raw variables away from the truth: a smooth depth bump, noisy albedo, shifted globals."""
    rng = np.random.default_rng(seed)
    h, w = problem.mask.shape
    v, u = np.mgrid[0:h, 0:w] / (h - 1)
    out = {}
    for n in names:
        x = problem.init_raw[n]
        if n == "depth":
            d = 0.05 * np.sin(np.pi * u) * np.cos(np.pi * v)
        else:
            d = 0.1 * rng.standard_normal(x.shape)
        out[n] = x + jnp.asarray(d, x.dtype)
    return out


def _flat(free, problem):
    x, unravel, fun = flatten_residuals(residuals, free)
    return x, unravel, lambda xx: fun(xx, problem)


# --------------------------------------------------------------------------- sparse Jacobian


CASES = {
    "pinhole-grey-prior": dict(camera="pinhole", names=("depth", "albedo"), lam=0.1),
    "orthographic-gauge": dict(camera="orthographic", names=("depth", "albedo"), lam=0.1),
    "pinhole-rgb-specular-globals": dict(
        camera="pinhole",
        names=("depth", "albedo", "specular", "shininess"),
        lam=0.1,
        channels=3,
        reflectance="blinn_phong",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_sparse_jacobian_equals_dense_jacfwd(case):
    c = CASES[case]
    refl = c.get("reflectance", "lambert")
    with jax.enable_x64(True):
        scene = _scene(c["camera"], c.get("channels"), refl)
        problem = _problem(scene, c["names"], c["lam"], refl)
        free0 = {n: problem.init_raw[n] for n in c["names"]}
        J = SJ.SparseJacobian(free0, problem)
        x, _, fun = _flat(_perturbed(problem, c["names"]), problem)
        dense = np.asarray(jax.jit(jax.jacfwd(fun))(x))
        sparse = J.jac(x)
        assert sparse.shape == dense.shape
        np.testing.assert_allclose(sparse.toarray(), dense, rtol=0, atol=1e-12 * np.abs(dense).max())
        # the pattern holds every non-zero, and is much sparser than dense
        pattern = J.sparsity.toarray() != 0
        assert not np.any((dense != 0) & ~pattern)
        assert J.nnz < 0.05 * dense.size
        r = np.asarray(fun(x))
        np.testing.assert_allclose(J.fun(x), r, rtol=0, atol=1e-14 * np.abs(r).max())


def test_sparse_jacobian_rejects_a_residual_beyond_the_stencil(monkeypatch):
    """A residual coupling pixels two apart aliases under the 3×3 colouring: the JVP check
    must catch it rather than return a wrong Jacobian."""
    real = SJ.residuals

    def far_reaching(free, problem):
        return real(free, problem) + (free["depth"] * shift(free["depth"], 2, 0),)

    monkeypatch.setattr(SJ, "residuals", far_reaching)
    with jax.enable_x64(True):
        scene = _scene("pinhole")
        problem = _problem(scene, ("depth",))
        with pytest.raises(ValueError, match="3x3 neighbourhood"):
            SJ.SparseJacobian({"depth": problem.init_raw["depth"]}, problem)


# --------------------------------------------------------------------------- structured normal operator


def _check_structured_step(problem, y, layout, rng):
    """The stencil StructuredDescent.query assembles (plus its global rows) against JᵀJ·v, and
    its gradient against Jᵀr, with J from ``jax.linearize`` of the flattened residuals; returns
    the descent state."""
    descent = StructuredDescent(layout).bind(problem)
    state = descent.query(y, None, descent.init(y, None))
    x, unravel, fun = _flat(y, problem)
    r, lin = jax.linearize(fun, x)
    lin_t = jax.linear_transpose(lin, x)
    v = jnp.asarray(rng.standard_normal((layout.num_fields,) + problem.mask.shape))
    v_flat, _ = ravel_pytree(layout.unstack(v, y))
    ref = layout.stack(unravel(lin_t(lin(v_flat))[0]))
    rows = state.global_rows
    got = apply_stencil(state.stencil, v)
    if rows.shape[0]:
        got = got + jnp.tensordot(jnp.tensordot(rows, v, axes=3), rows, axes=1)
    scale = float(jnp.max(jnp.abs(ref)))
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=0, atol=1e-10 * scale)
    grad_ref = layout.stack(unravel(lin_t(r)[0]))
    np.testing.assert_allclose(
        np.asarray(layout.stack(state.grad)),
        np.asarray(grad_ref),
        rtol=0,
        atol=1e-10 * float(jnp.max(jnp.abs(grad_ref))),
    )
    return state


@pytest.mark.parametrize("channels", [None, 3], ids=["grey", "rgb"])
@pytest.mark.parametrize("lam", [0.0, 0.1], ids=["no-prior", "prior"])
@pytest.mark.parametrize("camera", ["pinhole", "orthographic"])
def test_structured_normal_operator_and_gradient(camera, lam, channels):
    """The stencil StructuredDescent.query assembles (plus its global rows) is JᵀJ, and its
    gradient is Jᵀr, with J from ``jax.linearize`` of the flattened residuals."""
    names = ("depth", "albedo")
    with jax.enable_x64(True):
        scene = _scene(camera, channels)
        problem = _problem(scene, names, lam)
        y = _perturbed(problem, names)
        state = _check_structured_step(problem, y, PixelLayout(names, channels or 1), np.random.default_rng(1))
        assert (state.global_rows.shape[0] > 0) == (camera == "orthographic")


@pytest.mark.parametrize("camera", ["pinhole", "orthographic"])
def test_structured_normal_operator_with_depth_discontinuities(camera):
    """Cut neighbour pairs (Problem.cuts: one-sided differences there, no smoothness edge across
    them) in the assembled stencil and gradient: still JᵀJ and Jᵀr, and the stencil differs
    from the uncut one."""
    names = ("depth", "albedo")
    with jax.enable_x64(True):
        scene = _scene(camera, None)
        h, w = scene.shape
        cuts = np.zeros((2, h, w), bool)
        cuts[0, :, w // 2] = True  # a step between columns w/2 and w/2 + 1
        cuts[1, h // 3, : w // 2] = True
        problem = _problem(dataclasses.replace(scene, cuts=cuts), names, 0.1)
        assert problem.cuts is not None
        y = _perturbed(problem, names)
        rng = np.random.default_rng(2)
        state = _check_structured_step(problem, y, PixelLayout(names, 1), rng)
        uncut = _check_structured_step(eqx.tree_at(lambda p: p.cuts, problem, None), y, PixelLayout(names, 1), rng)
        assert not np.allclose(np.asarray(state.stencil), np.asarray(uncut.stencil))


@pytest.mark.parametrize("camera", ["pinhole", "orthographic"])
def test_structured_normal_operator_with_known_depth_prior(camera):
    """The partial-depth prior's "pixel" residuals (sparse known depths, per-pixel weights) in
    the assembled stencil and gradient: again JᵀJ and Jᵀr of the flattened residuals."""
    names = ("depth", "albedo")
    with jax.enable_x64(True):
        scene = _scene(camera)
        problem = _problem(scene, names, 0.1)
        rng = np.random.default_rng(2)
        m = np.asarray(problem.mask)
        known = m & (rng.random(m.shape) < 0.2)
        true = np.asarray(problem.template.depth)
        kd = jnp.asarray(np.where(known, true + 0.01 * rng.standard_normal(m.shape), 0.0))
        kw = jnp.asarray(np.where(known, rng.uniform(0.5, 2.0, m.shape), 0.0))
        problem = eqx.tree_at(lambda p: (p.known_depth, p.known_weight), problem, (kd, kw), is_leaf=lambda x: x is None)
        problem = eqx.tree_at(lambda p: p.loss, problem, LossWeights(lambda_albedo=0.1, depth_prior_weight=30.0))
        y = _perturbed(problem, names)
        layout = PixelLayout(names, 1)
        state = _check_structured_step(problem, y, layout, rng)
        # the prior is among the residuals: one "pixel" residual per known depth
        from sfs_jax.energy import prior_terms, to_physical

        terms = prior_terms(to_physical({**problem.init_raw, **y}, problem), problem, names)
        pixel = [np.asarray(res) for kind, res in terms if kind == "pixel"]
        assert len(pixel) == 1 and np.array_equal(pixel[0] != 0, known)

        # without the prior's term the operators differ at the known pixels: the test sees it
        plain = eqx.tree_at(lambda p: (p.known_depth, p.known_weight), problem, (None, None))
        descent0 = StructuredDescent(layout).bind(plain)
        state0 = descent0.query(y, None, descent0.init(y, None))
        diff = np.asarray(state.stencil[12, 0, 0] - state0.stencil[12, 0, 0])
        scale = float(jnp.max(jnp.abs(state.stencil[12, 0, 0])))
        assert np.all(diff[known] > 0) and np.allclose(diff[~known], 0.0, atol=1e-12 * scale)


# --------------------------------------------------------------------------- every solver fits


@pytest.fixture(scope="module")
def tiny_fit_scene():
    """A noise-free 16² sphere, and a copy whose 'truth' (the start under fit.init: truth) is
    perturbed: a smooth depth bump of 3 % of the radius and albedo 20 % too bright."""
    scene = make_scene("sphere", size=SIZE, num_lights=6, albedo="blobs")
    h, w = scene.shape
    v, u = np.mgrid[0:h, 0:w] / (h - 1)
    bump = 0.03 * np.sin(np.pi * u) * np.cos(np.pi * v)
    start = dataclasses.replace(
        scene,
        truth=dataclasses.replace(
            scene.truth,
            depth=np.where(scene.mask, scene.truth.depth + bump, scene.truth.depth).astype(np.float32),
            albedo=(1.2 * scene.truth.albedo).astype(np.float32),
        ),
    )
    return scene, start


def _fit(start, solver, log_depth):
    # cg_steps 300: the matrix-free solvers' CG is unpreconditioned and needs them here
    cfg = config_from_dict(
        {
            "fit": {"solver": solver, "init": "truth", "max_steps": 100, "cg_steps": 300, "log_depth": log_depth},
            "loss": {"data": "l2"},
        }
    )
    return fit_scene(start, cfg, log=None)


_FITS = {}


def _fitted(scenes, solver, log_depth=False):
    if (solver, log_depth) not in _FITS:
        _FITS[solver, log_depth] = _fit(scenes[1], solver, log_depth)
    return _FITS[solver, log_depth]


# depth as z (with fit.log_depth the matrix-free lm_generic / gauss_newton stop at depth RMSE
# ~1e-3 within 100 steps on this scene),
# and the structured LM also in log z, the default parameterisation
@pytest.mark.parametrize("solver, log_depth", [(s, False) for s in SOLVERS] + [("lm", True)])
def test_every_solver_fits_a_tiny_scene(tiny_fit_scene, solver, log_depth):
    scene, start = tiny_fit_scene
    m = scene.mask
    n_start = normals_from_depth(scene.camera, jnp.asarray(start.truth.depth), jnp.asarray(m))
    before = metrics(scene, start.truth.depth, n_start, start.truth.albedo)["model_mean_angular_error_deg"]
    res = _fitted(tiny_fit_scene, solver, log_depth)
    after = metrics(scene, res.depth, res.normals, res.albedo, res.images)
    assert before > 1.0
    assert after["model_mean_angular_error_deg"] < 0.02, after
    assert after["depth_rmse"] < 1e-4 and after["albedo_rel_error"] < 1e-4, after
    assert np.all(np.isfinite(res.depth))


def test_structured_and_generic_lm_agree(tiny_fit_scene):
    scene, _ = tiny_fit_scene
    m = scene.mask
    a, b = _fitted(tiny_fit_scene, "lm"), _fitted(tiny_fit_scene, "lm_generic")
    # float32 fits of depth ≈ 4–5: a few ulps × the conditioning of the depth scale
    assert np.max(np.abs(a.depth - b.depth)[m]) < 5e-5
    assert np.max(np.abs(a.albedo - b.albedo)[m] / scene.truth.albedo[m]) < 5e-5


# --------------------------------------------------------------------------- one solver, many problems

BATCH_NAMES = ("depth", "albedo")
BATCH_STEPS = 30


def _batch_solver(**kw):
    return StructuredLevenbergMarquardt(PixelLayout(BATCH_NAMES, 1), rtol=1e-9, atol=1e-12, **kw)


@pytest.fixture(scope="module")
def two_problems():
    """Two noise-free float64 problems of one structure with different images (other albedo
    blobs and lights), no prior (so the truth is the minimum), each with its own perturbed start."""
    with jax.enable_x64(True):
        scenes = [
            make_scene("sphere", size=SIZE, num_lights=4, albedo="blobs", seed=0),
            make_scene("sphere", size=SIZE, num_lights=4, albedo="blobs", seed=1, light_polar_deg=25.0),
        ]
        problems = [_problem(s, BATCH_NAMES) for s in scenes]
        starts = [_perturbed(p, BATCH_NAMES, seed=i) for i, p in enumerate(problems)]
    return problems, starts


def test_one_structured_solver_serves_different_problems(two_problems):
    """The solver holds hyperparameters only: one instance (and one compiled program) solves two
    problems with different images and lights, each to what a freshly built solver gives, and
    each to its own truth."""
    problems, starts = two_problems
    assert not np.allclose(np.asarray(problems[0].images), np.asarray(problems[1].images))
    with jax.enable_x64(True):
        solver = _batch_solver()
        assert not any(isinstance(x, jax.Array) for x in jax.tree.leaves(solver))  # no problem data inside
        clear_compiled()
        assert program_key((solver, starts[0], problems[0], BATCH_STEPS)) == program_key(
            (solver, starts[1], problems[1], BATCH_STEPS)
        )
        shared = []
        for y0, p in zip(starts, problems):
            value, steps, result = compiled_solve(solver, y0, p, BATCH_STEPS)(solver, y0, p, BATCH_STEPS)
            assert result == optx.RESULTS.successful and int(steps) < BATCH_STEPS
            shared.append(value)
        assert num_compiled() == 1  # one program for both problems
        for y0, p, got in zip(starts, problems, shared):
            fresh, _, _ = solve_least_squares(_batch_solver(), y0, p, BATCH_STEPS)
            for n in BATCH_NAMES:
                np.testing.assert_allclose(np.asarray(got[n]), np.asarray(fresh[n]), rtol=1e-12, atol=1e-12, err_msg=n)
                truth = np.asarray(p.init_raw[n])[np.asarray(p.mask)]
                np.testing.assert_allclose(np.asarray(got[n])[np.asarray(p.mask)], truth, rtol=0, atol=1e-5, err_msg=n)
        assert not np.allclose(np.asarray(shared[0]["albedo"]), np.asarray(shared[1]["albedo"]))


def test_vmap_of_one_structured_solver_solves_a_batch_of_problems(two_problems):
    """``jax.vmap`` of ``optx.least_squares`` with one solver over a stacked batch of two
    problems (their arrays stacked, their static structure shared) gives each problem's own
    solution."""
    problems, starts = two_problems
    with jax.enable_x64(True):
        solver = _batch_solver()
        single = [solve_least_squares(solver, y0, p, BATCH_STEPS)[0] for y0, p in zip(starts, problems)]
        stack = lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]) if eqx.is_array(xs[0]) else xs[0]  # noqa: E731
        batch_p = jax.tree.map(stack, *problems)
        batch_y = jax.tree.map(stack, *starts)
        p_axes = jax.tree.map(lambda x: 0 if eqx.is_array(x) else None, problems[0])

        @jax.jit
        def solve_batch(ys, ps):
            def one(y0, p):
                sol = optx.least_squares(residuals, solver, y0, args=p, max_steps=BATCH_STEPS, throw=False)
                return sol.value, sol.result

            return jax.vmap(one, in_axes=(0, p_axes))(ys, ps)

        values, results = solve_batch(batch_y, batch_p)
        assert np.all(np.asarray(results == optx.RESULTS.successful))
        for i, ref in enumerate(single):
            for n in BATCH_NAMES:
                scale = float(np.max(np.abs(np.asarray(ref[n]))))
                np.testing.assert_allclose(
                    np.asarray(values[n][i]), np.asarray(ref[n]), rtol=0, atol=1e-8 * scale, err_msg=f"{n}[{i}]"
                )


def test_program_key_is_structural():
    """The compile cache keys on structure: equal hyperparameters and shapes give one key whatever
    the objects and values; a changed static field, shape, dtype or scalar gives another; a leaf
    known only by its identity (a lambda) makes the solve uncacheable rather than id()-keyed."""
    layout = PixelLayout(BATCH_NAMES, 1)
    a = jnp.zeros((3, 4))
    key = program_key((StructuredLevenbergMarquardt(layout, verbose=StepPrinter("s")), {"depth": a}, 5))
    assert key is not None
    assert key == program_key(
        (
            StructuredLevenbergMarquardt(PixelLayout(BATCH_NAMES, 1), verbose=StepPrinter("s")),
            {"depth": jnp.ones((3, 4))},
            5,
        )
    )
    for other in [
        (StructuredLevenbergMarquardt(layout, verbose=StepPrinter("t")), {"depth": a}, 5),
        (StructuredLevenbergMarquardt(layout, cg_steps=7, verbose=StepPrinter("s")), {"depth": a}, 5),
        (StructuredLevenbergMarquardt(layout, rtol=1e-3, verbose=StepPrinter("s")), {"depth": a}, 5),
        (StructuredLevenbergMarquardt(layout, verbose=StepPrinter("s")), {"depth": jnp.zeros((4, 3))}, 5),
        (StructuredLevenbergMarquardt(layout, verbose=StepPrinter("s")), {"depth": a.astype(jnp.int32)}, 5),
        (StructuredLevenbergMarquardt(layout, verbose=StepPrinter("s")), {"depth": a}, 6),
    ]:
        assert program_key(other) != key
    assert program_key((StructuredLevenbergMarquardt(layout, verbose=lambda **kw: None), {"depth": a}, 5)) is None


# --------------------------------------------------------------------------- closed-form stencils


@pytest.mark.parametrize("shape", [(12, 12), (13, 11)], ids=["even", "odd"])
def test_galerkin_stencil_equals_probed_galerkin_product(shape):
    """The closed-form coarse stencil is R·A·P of the fine stencil, P bilinear, on a mask with a
    hole and odd sizes (what probing the composed operator with 25 colours gives)."""
    from sfs_jax.solvers.multigrid import (
        coarse_shape,
        extract_stencil,
        galerkin_stencil,
        prolong,
        restrict,
        stencil_mask,
    )

    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        F_ = 2
        v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
        mask = ((u - shape[1] / 2) ** 2 + (v - shape[0] / 2) ** 2 < (shape[0] / 2.2) ** 2) & ~((u == 6) & (v == 5))
        S = jnp.asarray(rng.standard_normal((25, F_, F_) + shape)) * stencil_mask(jnp.asarray(mask, jnp.float64))
        cs = coarse_shape(shape)
        cmask = np.asarray(restrict(jnp.asarray(mask, jnp.float64), cs)) > 0
        m, cm = jnp.asarray(mask, jnp.float64)[None], jnp.asarray(cmask, jnp.float64)[None]

        def galerkin(vc):
            return restrict(apply_stencil(S, prolong(vc * cm, shape) * m) * m, cs) * cm

        ref = extract_stencil(galerkin, cs, F_, jnp.float64)
        got = galerkin_stencil(S, jnp.asarray(cmask))
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=0, atol=1e-12)


@pytest.mark.parametrize("shape", [(16, 16), (15, 18)], ids=["even", "mixed"])
def test_v_cycle_corrects_the_constant_mode_of_a_mask_reaching_the_border(shape):
    """A Laplacian + ε·I on a mask that covers the whole grid: the constant is its softest mode
    (eigenvalue ε), which only the coarse grids can correct.  The coarse spaces must reproduce
    constants up to the border (an even grid's last row once got half a coarse node, and the
    V-cycle then returned a quarter of the constant); the preconditioned constant comes back."""
    from sfs_jax.solvers.multigrid import (
        build_hierarchy,
        coarse_shape,
        prolong,
        v_cycle,
    )

    with jax.enable_x64(True):
        mask = jnp.ones(shape, bool)
        m = mask.astype(jnp.float64)
        S = jnp.zeros((25, 1, 1) + shape, jnp.float64)
        centre, eps = OFFSETS.index((0, 0)), 1e-6
        for off in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            S = S.at[OFFSETS.index(off)].set(-1.0 * shift_plane(m, *off))  # Neumann: no neighbour off the mask
            S = S.at[centre].add(shift_plane(m, *off))
        S = S.at[centre].add(eps)
        one = m[None]
        assert float(jnp.max(jnp.abs(prolong(jnp.ones((1,) + coarse_shape(shape)), shape) - one))) == 0.0
        h = build_hierarchy(S, mask, 3)
        inv = block_inverse(S[centre], mask)
        back = v_cycle(h, S, inv, mask, apply_stencil(S, one))
        assert float(jnp.linalg.norm(back - one) / jnp.linalg.norm(one)) < 0.05


def test_v_cycle_stays_positive_definite_when_jacobi_alone_would_diverge():
    """A fourth-order stencil (∂⁴/∂u²∂v² + ε: λ_max(D⁻¹A) ≈ 7, like the depth stencil of a
    near-light fit, ≈ 3.6): damped Jacobi with a fixed ω = 0.6 diverges on its highest modes and
    the symmetric V-cycle is then indefinite — no CG preconditioner.  The damping of
    :func:`smoother_damping` keeps ω·λ_max < 2 on every grid, and the cycle SPD."""
    from sfs_jax.solvers.multigrid import (
        build_hierarchy,
        smoother_damping,
        stencil_mask,
        v_cycle,
    )

    with jax.enable_x64(True):
        shape = (14, 14)
        mask = jnp.ones(shape, bool)
        a = {-2: 1.0, -1: -4.0, 0: 6.0, 1: -4.0, 2: 1.0}
        S = jnp.stack([jnp.full(shape, a[du] * a[dv]) for du, dv in OFFSETS])[:, None, None]
        S = (S * stencil_mask(mask.astype(jnp.float64))).at[OFFSETS.index((0, 0))].add(1e-3)
        inv = block_inverse(S[OFFSETS.index((0, 0))], mask)
        n = shape[0] * shape[1]
        basis = jnp.eye(n).reshape((n, 1) + shape)
        A = jax.vmap(lambda e: apply_stencil(S, e).reshape(-1))(basis)
        lam_max = float(jnp.max(jnp.linalg.eigvals(jnp.diag(1.0 / jnp.diag(A)) @ A).real))
        assert lam_max > 2 / 0.6  # the case the fixed damping got wrong
        omega = float(smoother_damping(S, inv, mask))
        assert omega * lam_max < 2.0
        h = build_hierarchy(S, mask, 2)
        M = jax.vmap(lambda e: v_cycle(h, S, inv, mask, e).reshape(-1))(basis)
        assert float(jnp.max(jnp.abs(M - M.T))) < 1e-9
        assert float(jnp.min(jnp.linalg.eigvalsh(0.5 * (M + M.T)))) > 0.0


# --------------------------------------------------------------------------- small blocks


@pytest.mark.parametrize("F", [1, 2, 3, 5])
def test_small_inverse_matches_the_dense_inverse_of_badly_scaled_spd_blocks(F):
    """Per-pixel SPD blocks whose unknowns differ in scale by 1e6 (depth against albedo or
    specular): the unrolled Gauss–Jordan inverse agrees with LAPACK's."""
    from sfs_jax.model._math import small_inverse

    with jax.enable_x64(True):
        rng = np.random.default_rng(F)
        G = rng.normal(size=(7, F, F + 2))
        scale = np.diag(10.0 ** np.linspace(-3, 3, F))
        spd = G @ np.swapaxes(G, -1, -2) + 0.1 * np.eye(F)
        M = scale @ spd @ scale
        got = np.asarray(small_inverse(jnp.asarray(M)))
        np.testing.assert_allclose(got @ M, np.broadcast_to(np.eye(F), M.shape), atol=1e-8)
        # finite differences need entries well above check_grads' step: the unscaled blocks
        check_grads(small_inverse, (jnp.asarray(spd[:2]),), order=1, modes=["rev"], rtol=1e-5)


def test_det3_matches_numpy():
    from sfs_jax.model._math import det3

    M = np.random.default_rng(0).normal(size=(5, 4, 3, 3))
    np.testing.assert_allclose(np.asarray(det3(jnp.asarray(M))), np.linalg.det(M), rtol=1e-5, atol=1e-5)


def test_per_pixel_blocks_compile_without_batched_lapack_calls():
    """XLA:CPU runs a batched LAPACK LU by splitting its batch over the intra-op thread pool and
    waiting; two such calls at once deadlock a 2-core machine (the UW grey sphere's Blinn–Phong
    stage hung at a random LM step).  The multigrid hierarchy's block inverses and Woodham's
    per-pixel 3 × 3 solves are unrolled arithmetic instead: no LU in their programs."""
    from sfs_jax.baselines import woodham
    from sfs_jax.solvers.multigrid import build_hierarchy

    shape = (12, 12)
    mask = jnp.ones(shape, bool)
    S = jnp.zeros((25, 2, 2) + shape).at[12].set(jnp.eye(2)[..., None, None] * jnp.ones(shape))
    hier = jax.jit(build_hierarchy, static_argnums=2).lower(S, mask, 1).as_text()
    images = jnp.ones((4,) + shape)
    dirs = jnp.asarray([[0.3, 0.1, -1.0], [-0.3, 0.1, -1.0], [0.0, 0.3, -1.0], [0.0, -0.3, -1.0]])
    ps = jax.jit(woodham).lower(images, dirs, mask).as_text()
    for text in (hier, ps):
        assert "getrf" not in text


# --------------------------------------------------------------------------- the least damping


def test_least_damping_stays_far_below_the_depth_scale_valley():
    """The near-light (depth, albedo) normal matrix, Jacobi-scaled as the damping is, has one
    tiny eigenvalue whose mode is the depth scale (a near-constant depth step, the albedo
    following): ~6e-7 on this 16² sphere, and smaller on larger grids (~1e-8 at 256²).  Once λ
    has fallen, the least damping MIN_DAMPING·diag is all that damps that mode; at 1e-7 it
    shrank each Gauss–Newton step along it several-fold at 256² and fits crept to max_steps.
    It must stay ≤ 1e-4 of the eigenvalue here."""
    with jax.enable_x64(True):
        names = ("depth", "albedo")
        problem = _problem(_scene("pinhole"), names)
        y = {n: problem.init_raw[n] for n in names}
        x, unravel, fun = _flat(y, problem)
        J = np.asarray(jax.jacfwd(fun)(x))
        M = J.T @ J
        d = np.diag(M)
        keep = d > 1e-12 * d.max()  # the entries some residual sees (pixels inside the mask)
        dk = d[keep]
        w, V = np.linalg.eigh(M[np.ix_(keep, keep)] / np.sqrt(np.outer(dk, dk)))
        mode = np.zeros(x.size)
        mode[np.flatnonzero(keep)] = V[:, 0] / np.sqrt(dk)
        depth_ids = np.asarray(unravel(jnp.arange(x.size, dtype=jnp.float64))["depth"]).astype(int)
        depth_part = mode[depth_ids[np.asarray(problem.mask)]]
    assert abs(depth_part.mean()) > 5 * depth_part.std(), "the smallest mode is not the depth scale"
    assert w[0] < 1e-2 * w[1]  # a valley: one mode far below the rest
    assert MIN_DAMPING <= 1e-4 * w[0], (MIN_DAMPING, w[0])


# --------------------------------------------------------------------------- shared variables


def _dense_damped_step(problem, y, layout, lam):
    """−(JᵀJ + λ·D)⁻¹ Jᵀr over the mask's pixel entries and the shared variables, with D the
    floored diagonal StructuredDescent damps with, from the dense Jacobian."""
    x, unravel, fun = _flat(y, problem)
    J = jax.jacfwd(fun)(x)
    r = fun(x)
    M, g = J.T @ J, J.T @ r
    d = jnp.diagonal(M)
    mask = np.asarray(problem.mask)
    # which flat entries are masked pixels of each field, or shared
    idx = unravel(jnp.arange(x.size, dtype=jnp.float64))
    keep, floors = [], []
    for n in y:
        ids = np.asarray(idx[n]).astype(int)
        if n in layout.names:
            chans = ids[..., None] if ids.ndim == 2 else ids
            for c in range(chans.shape[-1]):
                sel = chans[..., c][mask]
                dd = np.asarray(d)[sel]
                keep.append(sel)
                floors.append(np.full(sel.size, 1e-4 * dd.mean() + np.finfo(np.float64).tiny ** 0.5))
        else:
            sel = ids.ravel()
            keep.append(sel)
            floors.append(None)
    shared = [k for k, f in zip(keep, floors) if f is None]
    shared_floor = 0.0
    if shared:
        dd = np.asarray(d)[np.concatenate(shared)]
        shared_floor = 1e-4 * dd.mean() + np.finfo(np.float64).tiny ** 0.5
    floors = [np.full(k.size, shared_floor) if f is None else f for k, f in zip(keep, floors)]
    keep, floors = np.concatenate(keep), np.concatenate(floors)
    Mk = np.asarray(M)[np.ix_(keep, keep)]
    damp = (lam + MIN_DAMPING) * np.maximum(np.asarray(d)[keep], floors)
    step = np.zeros(x.size)
    step[keep] = np.linalg.solve(Mk + np.diag(damp), -np.asarray(g)[keep])
    return unravel(jnp.asarray(step))


@pytest.mark.parametrize(
    "case",
    ["blinn_phong", "sphere_light", "sphere_light_no_prior", "rgb_specular_map_no_prior", "orthographic_no_prior"],
)
def test_structured_step_with_shared_variables_equals_dense_solve(case):
    """With shared variables (global specular and shininess; light radii) the structured step
    (pixel fields by CG, the shared block by its Schur complement) is the damped Gauss–Newton
    step of the dense Jacobian; without a smoothness prior the albedo and specular maps are
    eliminated per pixel first (:class:`Elimination`), and the step is still the dense one."""
    with jax.enable_x64(True):
        lam_albedo = 0.0 if case.endswith("no_prior") else 0.1
        layout = PixelLayout(("depth", "albedo"), 1)
        if case == "blinn_phong":
            scene = _scene("pinhole", reflectance="blinn_phong")
            names = ("depth", "albedo", "specular", "shininess")
            problem = _problem(scene, names, lam_albedo, reflectance="blinn_phong")
        elif case == "rgb_specular_map_no_prior":
            scene = _scene("pinhole", channels=3, reflectance="blinn_phong")
            names = ("depth", "albedo", "specular")
            problem = _problem(scene, names, lam_albedo, reflectance="blinn_phong")
            problem = eqx.tree_at(
                lambda p: p.template.material.specular, problem, jnp.full(scene.shape, 0.3, jnp.float64)
            )
            problem = dataclasses.replace(problem, specular_per_pixel=True)
            problem = eqx.tree_at(
                lambda p: p.init_raw,
                problem,
                {**problem.init_raw, "specular": jnp.full(scene.shape, -1.0, jnp.float64)},
            )
            layout = PixelLayout(("depth", "albedo", "specular"), 3)
        elif case == "orthographic_no_prior":  # directional lights: the depth gauge's global row
            scene = _scene("orthographic")
            names = ("depth", "albedo")
            problem = _problem(scene, names, lam_albedo)
        else:
            scene = make_scene("sphere", size=SIZE, num_lights=4, albedo="blobs", light_type="sphere", light_radius=1.0)
            names = ("depth", "albedo", "light_radius")
            problem = _problem(scene, names, lam_albedo)
        assert (local_fields(layout, problem) is None) == (lam_albedo > 0)
        y = _perturbed(problem, names)
        lam = 0.1
        descent = StructuredDescent(layout, lambda0=lam, cg_steps=400, cg_rtol=1e-13, multigrid=0).bind(problem)
        state = descent.query(y, None, descent.init(y, None))
        got, _ = descent.step(jnp.asarray(1.0), state)
        ref = _dense_damped_step(problem, y, layout, lam)
        assert set(got) == set(names)
        for n in names:
            scale = float(jnp.max(jnp.abs(ref[n])))
            assert scale > 0, n
            np.testing.assert_allclose(np.asarray(got[n]), np.asarray(ref[n]), rtol=0, atol=1e-6 * scale, err_msg=n)


def test_structured_lm_stops_once_its_step_is_small_though_residuals_still_move():
    """A noise-free 32² depth fit whose residual test (each residual within atol = 1e-9 of its
    last value) cannot pass at the residuals' floor: optimistix's rule (step *and* residuals
    small) ran 22 LM steps; with scipy's (either) it stops after a handful, on the same
    answer to well within the discretisation error."""
    import equinox as eqx

    from sfs_jax.config import StageConfig
    from sfs_jax.energy import to_physical
    from sfs_jax.fitting.metrics import metrics
    from sfs_jax.fitting.problem import build_problem, image_scale
    from sfs_jax.fitting.pyramid import crop_to_mask
    from sfs_jax.fitting.stages import run_stage
    from sfs_jax.fitting.start import initial_params

    sc, _ = crop_to_mask(make_scene(scene="sphere", size=32, num_lights=8, albedo="blobs", seed=0))
    cfg = config_from_dict(
        {
            "data": {"size": 32},
            "fit": {"solver": "lm", "max_steps": 30, "rtol": 1e-4, "atol": 1e-9},
            "loss": {"data": "l2"},
        }
    )
    template, _ = initial_params(sc.inputs(), cfg, sc.lights)
    template = eqx.tree_at(lambda p: p.material.albedo, template, jnp.asarray(sc.truth.albedo))
    problem = build_problem(sc, cfg, template, ("depth",))
    raw, rep = run_stage(
        StageConfig(name="depth", free=["depth"], loss="l2"), dict(problem.init_raw), problem, cfg, image_scale(sc)
    )
    assert rep.result == "successful" and rep.steps <= 10
    depth = np.asarray(to_physical(raw, problem).depth)
    n = np.asarray(normals_from_depth(sc.camera, jnp.asarray(depth), jnp.asarray(sc.mask)))
    m = metrics(sc, depth, n, np.asarray(sc.truth.albedo))
    assert m["depth_rel_rmse"] < 1e-5 and m["model_mean_angular_error_deg"] < 0.02


def test_dense_lm_finds_the_least_squares_minimum_of_a_few_parameters():
    """The model ladder's probe solver: a decaying exponential and an offset (three shared
    values, badly scaled against each other) fitted to noisy samples, against scipy's TRF."""
    from scipy.optimize import least_squares as scipy_lsq

    from sfs_jax.solvers.dense import dense_levenberg_marquardt

    t = np.linspace(0.0, 4.0, 60)
    rng = np.random.default_rng(0)
    y = 2.5 * np.exp(-1.3 * t) + 0.02 + 0.01 * rng.standard_normal(t.size)

    def fn(p, args):
        tt, yy = args
        return {"r": p["a"] * jnp.exp(-p["k"] * tt) + 1e-2 * p["b"] - yy}

    x0 = {"a": jnp.asarray(1.0), "k": jnp.asarray(0.5), "b": jnp.asarray(0.0)}
    args = (jnp.asarray(t, jnp.float32), jnp.asarray(y, jnp.float32))
    x, steps = jax.jit(dense_levenberg_marquardt, static_argnums=(0, 3))(fn, x0, args, 50)
    ref = scipy_lsq(lambda p: p[0] * np.exp(-p[1] * t) + 1e-2 * p[2] - y, [1.0, 0.5, 0.0], xtol=1e-12, ftol=1e-12).x
    np.testing.assert_allclose([float(x["a"]), float(x["k"]), float(x["b"])], ref, rtol=2e-3, atol=2e-3)
    assert 2 <= int(steps) < 50  # it stopped on its tolerance, not on the step limit


def test_dense_lm_stays_put_at_the_minimum_and_ignores_a_non_finite_trial():
    from sfs_jax.solvers.dense import dense_levenberg_marquardt

    # r = log(x) - log 2: from x = 40 the Gauss–Newton step δ = -x·log(x/2) ≈ -120 lands where
    # log is NaN; that trial is rejected and the damping grows until the steps are finite
    fn = lambda p, _: jnp.log(p) - jnp.log(2.0)  # noqa: E731
    x, steps = dense_levenberg_marquardt(fn, jnp.asarray(2.0), None, 20)
    assert float(x) == pytest.approx(2.0) and int(steps) <= 2
    x, steps = dense_levenberg_marquardt(fn, jnp.asarray(40.0), None, 40)
    assert np.isfinite(float(x)) and float(x) == pytest.approx(2.0, rel=1e-4)
