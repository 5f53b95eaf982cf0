"""Compiled programs: the bucket sizes a cropped grid is padded to, that the padding changes no
value on the mask (multigrid, the solve, a fit), and that a fit of a nearby size reuses the
compiled program of the first (counted in the compile cache of :mod:`sfs_jax.solvers.backends`,
never timed)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax.config import StageConfig, config_from_dict
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.problem import build_problem, image_scale
from sfs_jax.fitting.pyramid import bucket_shape, bucket_size, crop_params, crop_to_mask, uncrop, uncrop_params
from sfs_jax.fitting.stages import run_stage, with_stage_loss
from sfs_jax.fitting.start import initial_params, truth_start
from sfs_jax.solvers import PixelLayout, StructuredLevenbergMarquardt, clear_compiled, num_compiled
from sfs_jax.solvers.multigrid import (
    OFFSETS,
    apply_stencil,
    block_inverse,
    build_hierarchy,
    shift_plane,
    stencil_mask,
    v_cycle,
)
from sfs_jax.solvers.structured import pcg
from sfs_jax.synthetic import make_scene


def test_bucket_sizes_cover_every_side_within_thirty_percent():
    sides = np.arange(1, 1100)
    b = np.array([bucket_size(int(n)) for n in sides])
    assert np.all(b >= sides)
    assert np.all(np.diff(b) >= 0)
    assert np.all(b[sides > 16] <= np.ceil(1.3 * sides[sides > 16]))
    assert len(set(b.tolist())) <= 25  # a few dozen programs for every crop up to 1100 pixels
    # the crops of 112² and 120² synthetic scenes (94 and 102 pixels) share a bucket
    assert bucket_size(94) == bucket_size(102) == 104
    assert bucket_shape((94, 102)) == (104, 104)


def test_bucket_crop_pads_outside_the_mask():
    sc = make_scene(scene="sphere", size=32, num_lights=4, light_type="directional")
    cut, box = crop_to_mask(sc)
    pad, box2 = crop_to_mask(sc, bucket=True)
    assert box == box2
    h, w = cut.shape
    assert pad.shape == bucket_shape(cut.shape) and pad.shape != cut.shape
    assert not pad.mask[h:].any() and not pad.mask[:, w:].any()
    assert np.all(pad.images[:, h:] == 0) and np.all(pad.images[:, :, w:] == 0)
    np.testing.assert_array_equal(pad.mask[:h, :w], cut.mask)
    np.testing.assert_array_equal(pad.images[:, :h, :w], cut.images)
    assert (pad.camera.cx, pad.camera.cy) == (cut.camera.cx, cut.camera.cy)  # the padding keeps the origin
    np.testing.assert_array_equal(pad.truth.depth[:h, :w], cut.truth.depth)
    # back on the whole grid, the padding is gone
    np.testing.assert_array_equal(uncrop(pad.images, box, sc.shape, lead=1), uncrop(cut.images, box, sc.shape, lead=1))


def test_params_crop_and_uncrop_through_a_bucket():
    sc = make_scene(scene="sphere", size=32, num_lights=4, light_type="directional", albedo="blobs")
    cut, box = crop_to_mask(sc, bucket=True)
    whole = truth_start(sc, config_from_dict({"data": {"size": 32}}))
    padded = crop_params(whole, box, cut.shape)
    assert padded.depth.shape == cut.shape and padded.material.albedo.shape == cut.shape
    back = uncrop_params(padded, box, sc.shape)
    m = sc.mask
    np.testing.assert_array_equal(np.asarray(back.depth)[m], np.asarray(whole.depth)[m])
    np.testing.assert_array_equal(np.asarray(back.material.albedo)[m], np.asarray(whole.material.albedo)[m])


def _pad(a, shape):
    return jnp.pad(a, [(0, 0)] * (a.ndim - 2) + [(0, shape[0] - a.shape[-2]), (0, shape[1] - a.shape[-1])])


def _masked_operator(mask):
    """A symmetric positive definite 5 × 5 stencil (25, 1, 1, H, W), zero off ``mask``: Σ over
    the mask's edges of c·(x_i − x_j)² with varying c, plus a small identity."""
    h, w = mask.shape
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    c = jnp.asarray(1.0 + 0.5 * np.sin(0.3 * u + 0.2 * v), jnp.float32)
    S = jnp.zeros((25, 1, 1, h, w), jnp.float32)
    for du, dv in ((1, 0), (0, 1)):
        e = jnp.where(mask & shift_plane(mask, du, dv), c, 0.0)  # the edge i — i + (du, dv)
        back = shift_plane(e, -du, -dv)  # the same edges seen from their other pixel
        S = S.at[12, 0, 0].add(e + back)
        S = S.at[OFFSETS.index((du, dv)), 0, 0].add(-e).at[OFFSETS.index((-du, -dv)), 0, 0].add(-back)
    S = S.at[12, 0, 0].add(1e-2)
    return S * stencil_mask(mask.astype(jnp.float32))


def test_padding_leaves_multigrid_and_pcg_unchanged_on_the_mask():
    """The V-cycle and PCG on a grid zero-padded at the bottom and right give the unpadded
    values on the mask (float32 rounding): the coarse nodes stay aligned with the origin."""
    sc = make_scene(scene="sphere", size=32, num_lights=4, light_type="directional")
    cut, _ = crop_to_mask(sc)
    mask = jnp.asarray(cut.mask)
    shape = (cut.shape[0] + 2, cut.shape[1] + 2)
    pmask = _pad(mask, shape)
    S, Sp = _masked_operator(mask), _pad(_masked_operator(mask), shape)
    np.testing.assert_array_equal(np.asarray(Sp[..., : mask.shape[0], : mask.shape[1]]), np.asarray(S))
    rng = np.random.default_rng(0)
    b = jnp.asarray(rng.normal(size=(1,) + mask.shape), jnp.float32) * mask
    bp = _pad(b, shape)

    @jax.jit
    def solve(St, m, rhs):
        inv = block_inverse(St[12], m)
        h = build_hierarchy(St, m, 3, fine_inv=inv)
        x, k = pcg(lambda x: apply_stencil(St, x * m) * m, rhs, lambda r: v_cycle(h, St, inv, m, r), 12, 1e-6)
        return v_cycle(h, St, inv, m, rhs), x, k

    out = [tuple(np.asarray(a) for a in solve(St, m, rhs)) for St, m, rhs in ((S, mask, b), (Sp, pmask, bp))]
    (vc, x, k), (vcp, xp, kp) = out
    hh, ww = mask.shape
    assert np.abs(vc).max() > 0 and k > 1
    np.testing.assert_allclose(vcp[:, :hh, :ww], vc, rtol=1e-5, atol=1e-6 * np.abs(vc).max())
    np.testing.assert_allclose(xp[:, :hh, :ww], x, rtol=1e-4, atol=1e-5 * np.abs(x).max())
    assert kp == k


def test_pcg_solves_the_system():
    """The loop that applies the preconditioner once per pass converges to A⁻¹b."""
    mask = jnp.ones((12, 12), bool)
    S = _masked_operator(mask)
    b = jnp.asarray(np.random.default_rng(1).normal(size=(1, 12, 12)), jnp.float32)
    inv = block_inverse(S[12], mask)
    x, k = jax.jit(lambda b: pcg(lambda x: apply_stencil(S, x), b, lambda r: inv[0, 0][None] * r, 200, 1e-4))(b)
    r = np.asarray(apply_stencil(S, x) - b)
    assert np.linalg.norm(r) <= 1.5e-4 * np.linalg.norm(np.asarray(b)) and 1 < int(k) < 200


def _stage_fit(scene, bucket: bool, steps: int):
    """(the cut, the stage's raw values and report, the first LM step from the start), in the
    dtype JAX computes in (float64 under ``jax.enable_x64``)."""
    dtype = "float64" if jax.config.jax_enable_x64 else "float32"
    cfg = config_from_dict(
        {
            "data": {"size": scene.shape[0]},
            "fit": {"max_steps": steps, "init_depth": 5.0, "dtype": dtype, "rtol": 1e-12, "atol": 1e-12, "ftol": 0.0},
            "loss": {"data": "l2"},
        }
    )
    cut, _ = crop_to_mask(scene.inputs(), bucket=bucket)
    template, _ = initial_params(cut, cfg, cut.lights)
    problem = build_problem(cut, cfg, template, ("depth", "albedo"))
    st = StageConfig(name="l2", free=["depth", "albedo"], loss="l2")
    problem = with_stage_loss(problem, st, cfg, 1.0)
    raw, rep = run_stage(st, dict(problem.init_raw), problem, cfg, image_scale(cut))
    y = {n: problem.init_raw[n] for n in st.free}
    descent = StructuredLevenbergMarquardt(PixelLayout(("depth", "albedo"), 1)).descent

    @eqx.filter_jit
    def first_step(y, problem):
        d = descent.bind(problem)
        return d.step(jnp.asarray(0.5), d.query(y, None, d.init(y, None)))[0]

    return cut, raw, rep, first_step(y, problem)


@pytest.mark.slow
def test_padded_fit_equals_the_unpadded_one(x64):
    """A stage on the bucket-padded grid (30² → 32², the same multigrid depth) against the
    unpadded one, a fixed 6 steps (no stopping test: the step test's RMS counts the padding's
    zeros), in float64: the padding changes no value on the mask, so the first LM step, the
    depth and albedo after 6 steps and the energy agree to float64 rounding (1e-13 measured).
    In float32 they agree to 1e-6 for 4 steps, after which LM amplifies the steps' rounding
    along the least observed direction, the depth scale (3e-5 in log depth and 1.5e-4 in the
    energy after 6 steps): no test of the padding."""
    sc = make_scene(scene="sphere", size=32, num_lights=8, albedo="blobs", seed=0)
    cut, raw, rep, first = _stage_fit(sc, False, 6)
    pad, rawp, repp, firstp = _stage_fit(sc, True, 6)
    assert pad.shape != cut.shape and rep.steps == repp.steps == 6
    assert raw["depth"].dtype == jnp.float64
    h, w = cut.shape
    m = np.asarray(cut.mask)
    for n in ("depth", "albedo"):
        d, dp = np.asarray(first[n]), np.asarray(firstp[n])[:h, :w]
        np.testing.assert_allclose(dp[m], d[m], rtol=0, atol=1e-10 * np.abs(d[m]).max())
        a, b = np.asarray(raw[n]), np.asarray(rawp[n])[:h, :w]  # log depth from the start, log albedo
        assert np.abs(a[m]).max() > 1e-3  # the stage moved them
        np.testing.assert_allclose(b[m], a[m], rtol=0, atol=1e-10)
    assert np.isclose(rep.cost, repp.cost, rtol=1e-10)


@pytest.mark.slow
def test_a_nearby_size_reuses_the_compiled_program():
    """After a fit of the 32² sphere (a 30² crop), a fit of the 30² one (a 28² crop) runs the
    same programs: both crops are padded to 32², and the compile cache gains no program."""
    cfg = {
        "data": {"format": "synthetic", "scene": "sphere", "num_lights": 4, "light_type": "directional"},
        "fit": {"max_steps": 3, "multigrid": 0},
        "loss": {"data": "l2"},
    }
    clear_compiled()

    def fit(size):
        c = config_from_dict({**cfg, "data": {**cfg["data"], "size": size}})
        sc = make_scene(**c.data.scene_options())
        res = fit_scene(sc, c, log=None)
        assert np.isfinite(res.metrics["mean_angular_error_deg"])
        return res

    first = fit(32)
    n = num_compiled()
    assert n >= 1 and first.init["levels"] == [[32, 32]]
    second = fit(30)
    assert second.init["levels"] == [[32, 32]]
    assert num_compiled() == n
