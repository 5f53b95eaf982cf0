"""Normal integration: gradient formulas, round trips on analytic surfaces, masks, real data."""

import json
import time

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_data_dir
from jax.test_util import check_grads

from sfs_jax.apps.cli import main
from sfs_jax.errors import InputError
from sfs_jax.integration import (
    METHODS,
    bilateral_integrate_normals,
    depth_error_after_scale,
    depth_error_after_shift,
    frankot_chellappa,
    gradients_from_normals,
    integrate_normals,
    masked_poisson,
    poisson_dct,
)
from sfs_jax.integration_bilateral import bilateral_solve, discontinuity_strength
from sfs_jax.model.camera import OrthographicCamera, PinholeCamera, backproject
from sfs_jax.model.geometry import normals_from_depth, normals_from_gradients

H, W = 40, 48
PERSP = PinholeCamera(70.0, 72.0, 23.5, 19.5)
ORTHO = OrthographicCamera(0.8, 23.5, 19.5)
V, U = np.mgrid[0:H, 0:W]
ELLIPSE = ((U - 23.5) / 20) ** 2 + ((V - 19.5) / 16) ** 2 < 1
FULL = np.ones((H, W), bool)


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def surface(name, camera):
    """Analytic depth maps: a tilted plane, a sphere cap and a Gaussian bump (in scene units)."""
    rays = np.asarray(backproject(camera, jnp.ones((H, W))))
    if camera.orthographic:
        x, y = rays[..., 0], rays[..., 1]
        return {
            "plane": 100 + 0.3 * x - 0.2 * y,
            "sphere": 150 - np.sqrt(60.0**2 - x**2 - y**2),
            "bump": 100 + 5 * np.exp(-((x - 3) ** 2 + (y + 2) ** 2) / (2 * 8.0**2)),
        }[name]
    if name == "plane":  # the 3-D plane n·X = -100
        return -100.0 / (rays @ np.array([0.3, -0.2, -1.0]))
    if name == "sphere":  # the near intersection of each ray with a sphere
        c, r = np.array([0.0, 0.0, 150.0]), 60.0
        b, a = rays @ c, (rays * rays).sum(-1)
        return (b - np.sqrt(b * b - a * (c @ c - r * r))) / a
    x, y = 100 * rays[..., 0], 100 * rays[..., 1]
    return 100 + 5 * np.exp(-((x - 3) ** 2 + (y + 2) ** 2) / (2 * 8.0**2))


def relative_error(pred, gt, mask, camera):
    """Mean absolute depth error after the fitted scale (pinhole) or shift, / the depth range."""
    err = depth_error_after_shift if camera.orthographic else depth_error_after_scale
    return err(pred, gt, mask) / (gt[mask].max() - gt[mask].min())


# --------------------------------------------------------------------------- gradient formulas


def test_perspective_gradients_invert_normals_from_gradients():
    """∂log z/∂u = -n_x/(fx n·d): the exact per-pixel inverse of geometry's normal formula."""
    rng = np.random.default_rng(0)
    z = 100 + 10 * rng.random((H, W))
    zu, zv = rng.normal(0, 0.5, (2, H, W))
    n = normals_from_gradients(PERSP, z, zu, zv)
    p, q = gradients_from_normals(n, PERSP)
    np.testing.assert_allclose(p, zu / z, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(q, zv / z, rtol=1e-10, atol=1e-14)


def test_orthographic_gradients_invert_normals_from_gradients():
    rng = np.random.default_rng(1)
    zu, zv = rng.normal(0, 0.5, (2, H, W))
    n = normals_from_gradients(ORTHO, jnp.zeros((H, W)), zu, zv)
    p, q = gradients_from_normals(n, ORTHO)
    np.testing.assert_allclose(p, zu, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(q, zv, rtol=1e-10, atol=1e-14)


def test_grazing_normals_give_finite_gradients_and_depth():
    """n_z = 0 (and n·d = 0) is the kink of the formulas: the clamped denominator keeps them finite."""
    n = jnp.tile(jnp.array([0.0, 0.0, -1.0]), (H, W, 1)).at[10:14, 10:14].set(jnp.array([1.0, 0.0, 0.0]))
    for cam in (PERSP, ORTHO):
        p, q = gradients_from_normals(n, cam)
        assert np.isfinite(p).all() and np.isfinite(q).all()
        for method in METHODS:
            assert np.isfinite(integrate_normals(n, FULL, cam, method=method)).all()
        total = jax.jit(lambda m: jnp.sum(integrate_normals(m, FULL, cam, method="poisson")))
        value, grad = jax.value_and_grad(total)(n)
        assert np.isfinite(value) and np.isfinite(grad).all()


# --------------------------------------------------------------------------- solvers agree


def test_poisson_dct_is_the_full_mask_least_squares_solution():
    rng = np.random.default_rng(2)
    p, q = rng.normal(size=(2, H, W))
    z_dct = np.asarray(poisson_dct(p, q))
    z_sparse = masked_poisson(p, q, FULL, solver="spsolve")
    np.testing.assert_allclose(z_dct - z_dct.mean(), z_sparse - z_sparse.mean(), atol=1e-9)


@pytest.mark.parametrize("multigrid", [False, True], ids=["jacobi", "multigrid"])
def test_masked_cg_matches_sparse_solve(multigrid):
    """Both pin the first pixel of each connected component: the same solution, two blobs here,
    with either preconditioner."""
    rng = np.random.default_rng(3)
    p, q = rng.normal(size=(2, H, W))
    blobs = ELLIPSE & (np.abs(U - 23.5) > 2)
    a = masked_poisson(p, q, blobs, solver="spsolve")
    b = np.asarray(masked_poisson(p, q, blobs, solver="cg", multigrid=multigrid))
    np.testing.assert_allclose(b, a, atol=1e-7)


def test_frankot_chellappa_integrates_a_periodic_field_exactly():
    """A single cosine mode of the mirror-extended grid is reproduced to machine precision."""
    k, l = 3, 2
    wu, wv = np.pi * k / W, np.pi * l / H
    uu, vv = U + 0.5, V + 0.5  # the even extension about the half-pixel border
    z = np.cos(wu * uu) * np.cos(wv * vv)
    p = -wu * np.sin(wu * uu) * np.cos(wv * vv)
    q = -wv * np.cos(wu * uu) * np.sin(wv * vv)
    np.testing.assert_allclose(frankot_chellappa(p, q), z - z.mean(), atol=1e-12)


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("camera", [PERSP, ORTHO], ids=["perspective", "orthographic"])
@pytest.mark.parametrize("name", ["plane", "sphere", "bump"])
@pytest.mark.parametrize("method", METHODS)
def test_round_trip_full_rectangle(camera, name, method):
    """depth → normals (central differences) → integrate: the only error is discretisation,
    O(h²·z''') — measured ≤ 1.3e-3 of the depth range; exact for the orthographic plane."""
    z = surface(name, camera)
    n = normals_from_depth(camera, jnp.asarray(z), jnp.asarray(FULL))
    zz = integrate_normals(n, FULL, camera, method=method)
    tol = 1e-12 if (name == "plane" and camera.orthographic and method != "fft") else 2e-3
    assert relative_error(zz, z, FULL, camera) < tol


@pytest.mark.parametrize("camera", [PERSP, ORTHO], ids=["perspective", "orthographic"])
@pytest.mark.parametrize("name", ["plane", "sphere", "bump"])
def test_round_trip_in_an_elliptic_mask(camera, name):
    """Only the masked solver sees the mask's border; the rectangle solvers integrate the zero
    gradients outside it too, and are measurably worse (3e-2 vs < 1e-6 of the range for a plane)."""
    z = surface(name, camera)
    n = normals_from_depth(camera, jnp.asarray(z), jnp.asarray(ELLIPSE))
    masked = relative_error(integrate_normals(n, ELLIPSE, camera, method="masked_poisson"), z, ELLIPSE, camera)
    cg = relative_error(integrate_normals(n, ELLIPSE, camera, method="masked_poisson", solver="cg"), z, ELLIPSE, camera)
    rect = relative_error(integrate_normals(n, ELLIPSE, camera, method="poisson"), z, ELLIPSE, camera)
    assert masked < (1e-6 if name == "plane" else 2e-3)
    assert abs(cg - masked) < 1e-6
    assert masked < 0.7 * rect


def test_median_depth_fixes_the_scale_and_the_shift():
    zp = surface("sphere", PERSP)
    n = normals_from_depth(PERSP, jnp.asarray(zp))
    zz = np.asarray(integrate_normals(n, FULL, PERSP, median_depth=np.median(zp)))
    assert np.median(zz) == pytest.approx(np.median(zp), rel=1e-12)
    assert np.abs(zz - zp).mean() < 2e-3 * np.ptp(zp)
    zo = surface("sphere", ORTHO)
    n = normals_from_depth(ORTHO, jnp.asarray(zo))
    zz = np.asarray(integrate_normals(n, FULL, ORTHO, median_depth=np.median(zo)))
    assert np.abs(zz - zo).mean() < 2e-3 * np.ptp(zo)


def test_depth_error_helpers():
    rng = np.random.default_rng(4)
    gt = 100 + rng.random((H, W))
    assert depth_error_after_scale(gt / 7.0, gt, FULL) < 1e-12
    assert depth_error_after_shift(gt - 3.0, gt, FULL) < 1e-12
    checker = np.where((U + V) % 2 == 0, 0.1, -0.1)  # median 0: the fitted shift is exactly 3
    assert depth_error_after_shift(gt - 3.0 + checker, gt, FULL) == pytest.approx(0.1, rel=1e-9)
    assert depth_error_after_shift(gt - 3.0 + checker, gt, FULL, metric="rmse") == pytest.approx(0.1, rel=1e-9)
    assert depth_error_after_scale((gt + checker) / 7.0, gt, FULL) == pytest.approx(0.1, rel=0.02)


# --------------------------------------------------------------------------- gradients


def _small_scene():
    h, w = 8, 9
    cam = PinholeCamera(20.0, 20.0, 4.0, 3.5)
    v, u = np.mgrid[0:h, 0:w]
    z = 50 + 2 * np.sin(u / 3.0) * np.cos(v / 4.0)
    mask = np.ones((h, w), bool)
    mask[0, :3] = False
    return cam, mask, normals_from_depth(cam, jnp.asarray(z), jnp.asarray(mask))


@pytest.mark.parametrize("camera", ["perspective", "orthographic"])
def test_check_grads_gradients_from_normals(camera):
    """The nonlinear step, normals → (p, q): orders 1 and 2, forward and reverse."""
    cam, _, n = _small_scene()
    cam = cam if camera == "perspective" else OrthographicCamera(0.5, 4.0, 3.5)
    check_grads(jax.jit(lambda m: jnp.stack(gradients_from_normals(m, cam))), (n,), order=2, modes=("fwd", "rev"))


def test_check_grads_perspective_integration():
    """The whole pipeline (gradients, DCT solve, exp, median scale): orders 1 and 2."""
    cam, mask, n = _small_scene()
    depth = jax.jit(lambda m: integrate_normals(m, mask, cam, method="poisson", median_depth=50.0))
    check_grads(depth, (n,), order=2, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("solver", ["dct", "fft", "cg", "cg_multigrid"])
def test_check_grads_linear_solvers(solver):
    """The solvers are linear in (p, q), so order 1 covers them (CG is differentiated implicitly)."""
    _, mask, _ = _small_scene()
    rng = np.random.default_rng(5)
    p, q = rng.normal(size=(2,) + mask.shape)
    fn = {
        "dct": poisson_dct,
        "fft": frankot_chellappa,
        "cg": lambda a, b: masked_poisson(a, b, mask, solver="cg"),
        "cg_multigrid": lambda a, b: masked_poisson(a, b, mask, solver="cg", multigrid=True),
    }[solver]
    check_grads(jax.jit(fn), (p, q), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)


# --------------------------------------------------------------------------- bad input


def test_bad_input_raises():
    n = jnp.tile(jnp.array([0.0, 0.0, -1.0]), (H, W, 1))
    with pytest.raises(ValueError, match="method"):
        integrate_normals(n, FULL, PERSP, method="spline")
    with pytest.raises(ValueError, match="mask"):
        integrate_normals(n, FULL[:-1], PERSP)
    with pytest.raises(ValueError, match="normals"):
        integrate_normals(n[..., :2], FULL, PERSP)
    with pytest.raises(ValueError, match="solver"):
        masked_poisson(n[..., 0], n[..., 1], FULL, solver="lsmr")
    with pytest.raises(ValueError, match="metric"):
        depth_error_after_shift(n[..., 2], n[..., 2], FULL, metric="max")


# --------------------------------------------------------------------------- depth steps


def flap_scene():
    """A depth step that ends inside the image: the far plane z = 0, and in its top-right part
    a flap z = -c (v1 - v) that rises towards the camera from the fold at row v1.  The normals are
    exact on both planes; the step along column u0 (height c (v1 - v)) is in no normal, only in
    the field's failure to integrate around the step's end.  Orthographic, pixel size 1."""
    u0, v1, c = 24, 28, 0.5
    flap = (U >= u0) & (V < v1)
    z = np.where(flap, -c * (v1 - V), 0.0)
    n = np.stack([np.zeros((H, W)), np.where(flap, c, 0.0), -np.ones((H, W))], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True), z, u0, OrthographicCamera(1.0, 23.5, 19.5)


def test_bilateral_keeps_a_depth_step_that_masked_poisson_smooths():
    """Row 8: a 10-unit step.  Masked Poisson spreads it (measured jump 0.14, mean error 2.5);
    the bilateral weights cut the stencil there (jump 8.6, mean error 0.54) and nowhere on the
    fold's continuous side (row 35)."""
    n, z, u0, cam = flap_scene()
    true_jump = z[8, u0] - z[8, u0 - 1]
    zp = np.asarray(integrate_normals(n, FULL, cam, method="masked_poisson"))
    zb, weights = bilateral_integrate_normals(n, FULL, cam)
    zb = np.asarray(zb)
    zp, zb = zp - np.median(zp - z), zb - np.median(zb - z)
    assert abs(zp[8, u0] - zp[8, u0 - 1]) < 0.1 * abs(true_jump)
    assert abs(zb[8, u0] - zb[8, u0 - 1] - true_jump) < 0.2 * abs(true_jump)
    assert np.abs(zb - z).mean() < np.abs(zp - z).mean() / 3
    strength = discontinuity_strength(weights, FULL)
    assert strength[8, u0 - 1] > 0.9 and strength[8, u0] > 0.9
    assert strength[35].max() < 0.1 and strength[:, : u0 - 2].max() < 0.1
    assert weights.u.shape == (H, W) and weights.iterations > 1


def test_integrate_command_writes_the_discontinuities(tmp_path):
    """``sfs-jax integrate --method bilateral``: discontinuities.png is white on the flap's step
    and black on the continuous fold; report.json counts the cut pixels."""
    n, z, u0, _ = flap_scene()
    np.save(tmp_path / "n.npy", n)
    out = tmp_path / "out"
    args = ["integrate", str(tmp_path / "n.npy"), "--frame", "opencv", "--method", "bilateral", "--out", str(out)]
    assert main(args) == 0
    cuts = iio.imread(out / "discontinuities.png")
    assert cuts.shape == (H, W) and cuts.dtype == np.uint8
    assert cuts[8, u0] > 230 and cuts[35].max() < 25
    report = json.loads((out / "report.json").read_text())
    assert 0.0 < report["discontinuous_fraction"] < 0.1 and report["method"] == "bilateral"


def test_bilateral_with_uniform_weights_is_masked_poisson():
    """With every weight ½ (k → 0) and a constant slope scale, the one-sided problem is the
    masked Poisson problem (docs/model.md, Baselines: bilateral normal integration)."""
    rng = np.random.default_rng(4)
    p, q = rng.normal(size=(2, H, W)) * 0.1
    ones = np.ones((H, W))
    zp = masked_poisson(p, q, ELLIPSE)
    z0, _ = bilateral_solve(p, q, ones, ones, ELLIPSE, k=1e-12, max_iter=1)
    a, b = zp[ELLIPSE], z0[ELLIPSE]
    np.testing.assert_allclose(b - b.mean(), a - a.mean(), atol=1e-9)


def test_bilateral_bad_input_raises():
    ones = np.ones((H, W))
    with pytest.raises(InputError, match="sharpness"):
        bilateral_solve(ones, ones, ones, ones, FULL, k=0.0)
    with pytest.raises(InputError, match="max_iter"):
        bilateral_solve(ones, ones, ones, ones, FULL, max_iter=0)


# --------------------------------------------------------------------------- real data


def load_normal_integration_object(folder):
    """DiLiGenT normal map + true depth (Cao et al. 2022 release).  ``normal_map.png`` stores
    (n_x, -n_y, -n_z) of the OpenCV-frame normal as (RGB/255)·2 - 1 (the OpenGL frame: y up,
    z towards the viewer); checked against normals_from_depth(depth_gt): median 0.5° apart."""
    rgb = iio.imread(folder / "normal_map.png").astype(np.float64)
    n = (rgb / 255.0 * 2.0 - 1.0) * np.array([1.0, -1.0, -1.0])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    mask = iio.imread(folder / "mask.png") > 0
    mask = mask if mask.ndim == 2 else mask[..., 0]
    depth = np.load(folder / "depth_gt.npz")["depth_gt"].astype(np.float64)
    K = np.loadtxt(folder / "K.txt")
    return n, mask, depth, PinholeCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2])


# Mean absolute depth error (mm) after the median scale fit, full resolution, masked Poisson:
# bear 0.67, buddha 0.70, cat 3.58, cow 0.15, pot1 0.95, pot2 0.18 (depth ranges 39–64 mm at
# ~1.5 m).  The integrator itself is not the limit: integrating normals_from_depth(depth_gt)
# gives 0.016–0.11 mm.  What remains is the data: 8-bit normals and the depth discontinuities
# (cat's ears, buddha's sleeves) a smooth integrator must bridge.  The bounds are these figures
# plus 25 %; the full-rectangle DCT solver, blind to the mask, gets 1.7–4.8 mm.
REAL_BOUNDS_MM = {"bear": 0.85, "buddha": 0.9, "cat": 4.5, "cow": 0.2, "pot1": 1.2, "pot2": 0.25}


@pytest.mark.parametrize("name", sorted(REAL_BOUNDS_MM))
def test_perspective_integration_on_diligent_normals(name):
    folder = shared_data_dir("normal_integration", name)
    n, mask, depth, cam = load_normal_integration_object(folder)
    t0 = time.perf_counter()
    z = integrate_normals(n, mask, cam, method="masked_poisson", median_depth=np.median(depth[mask]))
    elapsed = time.perf_counter() - t0
    err = depth_error_after_scale(z, depth, mask)
    rect = depth_error_after_scale(integrate_normals(n, mask, cam, method="poisson"), depth, mask)
    print(f"{name}: masked Poisson {err:.3f} mm ({elapsed:.2f} s), rectangle DCT {rect:.3f} mm")
    assert err < REAL_BOUNDS_MM[name]
    assert err < rect


# Bilateral integration, same evaluation (benchmarks/integration.py): cat 0.102 mm (masked
# Poisson 3.58; BiNI's own code 0.074, whose figure owes to its inexact conjugate-gradient
# solves: the exact solve with BiNI's final weights gives 0.098).  Bound: the measurement + 25 %.
BILATERAL_CAT_BOUND_MM = 0.13


@pytest.mark.slow
def test_bilateral_integration_on_diligent_cat():
    folder = shared_data_dir("normal_integration", "cat")
    n, mask, depth, cam = load_normal_integration_object(folder)
    z, weights = bilateral_integrate_normals(n, mask, cam, median_depth=np.median(depth[mask]))
    err = depth_error_after_scale(z, depth, mask)
    strength = discontinuity_strength(weights, mask)
    print(f"cat: bilateral {err:.3f} mm in {weights.iterations} steps, {np.mean(strength[mask] > 0.5):.3%} cut")
    assert err < BILATERAL_CAT_BOUND_MM
    assert 0.0 < np.mean(strength[mask] > 0.5) < 0.1
