"""Reflectance: Blinn–Phong and Phong lobes, the pixel model, gradients at awkward places."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from sfs_jax.model.reflectance import Material, blinn_phong_lobe, phong_lobe, shade_pixel


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_geometry(key, h, w):
    """Normals facing the camera (n_z < 0), view and light directions in the front hemisphere."""
    k1, k2, k3 = jax.random.split(key, 3)
    n = unit(np.asarray(jax.random.normal(k1, (h, w, 3))) * [0.5, 0.5, 0.2] + [0, 0, -1])
    v = unit(np.asarray(jax.random.normal(k2, (h, w, 3))) * [0.2, 0.2, 0.1] + [0, 0, -1])
    l = unit(np.asarray(jax.random.normal(k3, (h, w, 3))) * [0.6, 0.6, 0.3] + [0, 0, -1])
    return n, v, l


def lobe_configurations(n_dot_h, beta=0.4):
    """Unit (n, l, v) with a prescribed n·h and the light and view at ±beta about h, n·l > 0."""
    h = unit([0.1, -0.2, -1.0])
    t = unit(np.cross(h, [1.0, 0.0, 0.0]))
    c = np.asarray(n_dot_h)[..., None]
    n = c * h + np.sqrt(1 - c**2) * t
    l = np.cos(beta) * h + np.sin(beta) * t
    v = np.cos(beta) * h - np.sin(beta) * t
    return n, np.broadcast_to(l, n.shape), np.broadcast_to(v, n.shape)


@pytest.mark.parametrize("alpha", [0.5, 1.0, 7.3, 60.0])
def test_blinn_phong_lobe_formula(x64, alpha):
    n, v, l = random_geometry(jax.random.PRNGKey(0), 6, 7)
    hv = unit(l + v)
    expected = np.maximum(np.sum(n * hv, -1), 0.0) ** alpha
    np.testing.assert_allclose(blinn_phong_lobe(n, l, v, alpha), expected, rtol=1e-13, atol=1e-300)


@pytest.mark.parametrize("alpha", [0.5, 1.0, 7.3, 60.0])
def test_phong_lobe_formula(x64, alpha):
    n, v, l = random_geometry(jax.random.PRNGKey(1), 6, 7)
    r = 2 * np.sum(n * l, -1, keepdims=True) * n - l
    np.testing.assert_allclose(np.linalg.norm(r, axis=-1), 1.0, atol=1e-14)  # a mirror direction
    expected = np.maximum(np.sum(r * v, -1), 0.0) ** alpha
    np.testing.assert_allclose(phong_lobe(n, l, v, alpha), expected, rtol=1e-13, atol=1e-300)


def test_lobes_peak_at_the_mirror_configuration(x64):
    n, l, v = lobe_configurations(np.array([1.0]))
    for lobe in (blinn_phong_lobe, phong_lobe):
        np.testing.assert_allclose(lobe(n, l, v, 20.0), 1.0, atol=1e-12)


@pytest.mark.parametrize("lobe", ["none", "blinn_phong", "phong"])
@pytest.mark.parametrize("colour", [False, True])
def test_shade_pixel_formula(x64, lobe, colour):
    """Î = g · (b + k_e + a·E + s·lobe·E'), the lobe only where n·l > 0."""
    h, w = 5, 6
    n, v, l = random_geometry(jax.random.PRNGKey(2), h, w)
    l[0, :3] = -l[0, :3]  # some pixels lit from behind
    rng = np.random.default_rng(0)
    E = np.maximum(np.sum(n * l, -1), 0.0) * 0.8
    Es = np.full((h, w), 0.8)
    albedo = rng.uniform(0.2, 0.9, (h, w, 3) if colour else (h, w))
    spec = rng.uniform(0.0, 0.5, (h, w))
    mat = Material(albedo, specular=spec, shininess=12.0, ambient=0.03, emission=0.01, lobe=lobe)
    out = shade_pixel(mat, n, v, E, l, Es, gain=1.7)
    if lobe == "blinn_phong":
        lob = np.maximum(np.sum(n * unit(l + v), -1), 0.0) ** 12.0
    elif lobe == "phong":
        lob = np.maximum(np.sum((2 * np.sum(n * l, -1, keepdims=True) * n - l) * v, -1), 0.0) ** 12.0
    else:
        lob = np.zeros((h, w))
    lob = np.where(np.sum(n * l, -1) > 0, lob, 0.0)
    assert np.any((lob == 0) & (np.sum(n * l, -1) <= 0))
    ex = (lambda x: x[..., None]) if colour else (lambda x: x)
    expected = 1.7 * (0.03 + 0.01 + albedo * ex(E) + ex(spec * lob * Es))
    assert out.shape == albedo.shape
    np.testing.assert_allclose(out, expected, rtol=1e-13)


def test_per_channel_specular_with_colour_albedo(x64):
    n, v, l = random_geometry(jax.random.PRNGKey(3), 4, 5)
    albedo = np.full((4, 5, 3), 0.5)
    spec = np.broadcast_to([0.1, 0.2, 0.3], (4, 5, 3))
    ones = np.ones((4, 5))
    out = shade_pixel(Material(albedo, spec, 5.0, lobe="blinn_phong"), n, v, 0 * ones, l, ones)
    lob = np.where(np.sum(n * l, -1) > 0, np.maximum(np.sum(n * unit(l + v), -1), 0) ** 5.0, 0)
    np.testing.assert_allclose(out, spec * lob[..., None], rtol=1e-13)


def test_invalid_lobe_raises():
    with pytest.raises(ValueError, match="lobe"):
        Material(0.5, lobe="cook_torrance")


# ----------------------------------------------------------------------------- gradients


def _shade(lobe, n, l, v, E, Es):
    def f(albedo, specular, shininess, normals):
        mat = Material(albedo, specular, shininess, ambient=0.02, lobe=lobe)
        return shade_pixel(mat, normals, v, E, l, Es, gain=1.3)

    return jax.jit(f)


# n·h = ±0.02, ±0.01 and 0.3, 0.9: either side of the clamp.  Near it x^α (α < 1) varies on the
# scale of x itself, so the finite-difference truncation error is ~(step/x)²: check_grads'
# default step 1e-4 leaves 1e-4 at x = 0.01, above its float64 tolerance 1e-5; a step of 1e-6
# (at the default tolerance) leaves 1e-8, and round-off (1e-16/1e-6) stays below that.
EPS = 1e-6
NEAR_KINK = np.array([-0.02, -0.01, 0.01, 0.02, 0.3, 0.9])


@pytest.mark.parametrize("lobe", ["blinn_phong", "phong"])
@pytest.mark.parametrize("shininess", [0.6, 1.0, 4.0, 30.0])
def test_shade_pixel_check_grads_near_the_clamp(x64, lobe, shininess):
    n, l, v = lobe_configurations(NEAR_KINK)
    if lobe == "phong":  # put r·v (not n·h) at the offsets: v = mirror of l about n, tilted
        r = 2 * np.sum(n * l, -1, keepdims=True) * n - l
        t = unit(np.cross(r, [0.0, 1.0, 0.0]))
        c = NEAR_KINK[:, None]
        v = c * r + np.sqrt(1 - c**2) * t
    assert np.all(np.sum(n * l, -1) > 0.05)  # the n·l > 0 gate stays away too
    n, l, v = n[None], l[None], v[None]
    k = n.shape[1]
    E, Es = np.sum(n * l, -1) * 0.7, np.full((1, k), 0.7)
    f = _shade(lobe, n, l, v, E, Es)
    args = (np.linspace(0.3, 0.8, k)[None], np.linspace(0.1, 0.6, k)[None], shininess, n)
    check_grads(f, args, order=2, modes=("fwd", "rev"), eps=EPS)


def mirror(n, l):
    return 2 * np.sum(n * l, -1, keepdims=True) * n - l


@pytest.mark.parametrize("lobe", ["blinn_phong", "phong"])
@pytest.mark.parametrize("shininess", [0.0, 0.5, 1.0, 8.0])
def test_shade_pixel_gradients_finite_at_the_clamp(x64, lobe, shininess):
    """Exactly at the clamp of the lobe (n·h = 0, or r·v = 0 for Phong), at n·l = 0 (the gate)
    and with l = -v (a zero-length half vector, lobe live: n·l > 0): values and first and
    second derivatives finite."""
    n, l, v = lobe_configurations(np.array([0.0, 0.5]))
    if lobe == "phong":
        r = mirror(n, l)
        v = np.stack([unit(np.cross(r[0], [0.0, 1.0, 0.0])), unit(r[1] + 0.3 * unit(np.cross(r[1], [0.0, 1.0, 0.0])))])
    grazing = unit(np.cross(n[1], [1.0, 0.0, 0.0]))  # n·l = 0
    behind = -v[1]  # l = -v
    n_behind = unit(behind + 0.3 * unit(np.cross(behind, [0.0, 1.0, 0.0])))
    n = np.stack([n[0], n[1], n[1], n_behind])
    l = np.stack([l[0], l[1], grazing, behind])
    v = np.stack([v[0], v[1], v[1], v[1]])
    assert abs(np.sum(n[2] * l[2])) < 1e-15 and np.all(l[3] + v[3] == 0) and np.sum(n[3] * l[3]) > 0
    if lobe == "blinn_phong":
        assert abs(np.sum(n[0] * unit(l[0] + v[0]))) < 1e-15
    else:
        assert abs(np.sum(mirror(n[0], l[0]) * v[0])) < 1e-15
    n, l, v = n[None], l[None], v[None]
    E, Es = np.maximum(np.sum(n * l, -1), 0) * 0.7, np.full((1, 4), 0.7)
    f = _shade(lobe, n, l, v, E, Es)
    args = (np.full((1, 4), 0.5), np.full((1, 4), 0.4), shininess, n)
    assert bool(jnp.all(jnp.isfinite(f(*args))))
    for i in range(4):
        g = jax.jit(jax.jacrev(f, argnums=i))(*args)
        assert bool(jnp.all(jnp.isfinite(g))), f"d/d arg {i} not finite"
        hh = jax.jit(jax.jacfwd(jax.jacrev(f, argnums=i), argnums=i))(*args)
        assert bool(jnp.all(jnp.isfinite(hh))), f"d²/d arg {i}² not finite"
    # and w.r.t. the light direction itself, through the zero-length half vector
    shade_l = lambda l: shade_pixel(Material(0.5, 0.4, shininess, lobe=lobe), n, v, E, l, Es)
    assert bool(jnp.all(jnp.isfinite(jax.jit(jax.jacrev(shade_l))(l))))


def test_zero_length_half_vector_gives_no_highlight(x64):
    n = np.array([[[0.0, 0.0, -1.0]]])
    l = unit(np.array([[[0.3, 0.0, -1.0]]]))
    v = -l  # l + v = 0: the half vector does not exist
    assert np.sum(n * l) > 0
    np.testing.assert_array_equal(blinn_phong_lobe(n, l, v, 3.0), 0.0)
    g = jax.grad(lambda l: blinn_phong_lobe(n, l, v, 3.0).sum())(l)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_shininess_below_one_is_finite_and_differentiable(x64):
    """α < 1: d/dx x^α is unbounded as x → 0+, so check_grads where n·h ≥ 0.01, and finite at 0."""
    n, l, v = lobe_configurations(np.array([0.0, 0.01, 0.05, 0.5]))
    for alpha in (0.1, 0.5, 0.9):
        lob = jax.jit(lambda a, n: blinn_phong_lobe(n, l, v, a))
        np.testing.assert_allclose(lob(alpha, n)[1:], np.array([0.01, 0.05, 0.5]) ** alpha, rtol=1e-12)
        assert float(lob(alpha, n)[0]) == 0.0
        for argnum in (0, 1):
            g = jax.jacrev(lob, argnums=argnum)(alpha, n)
            assert bool(jnp.all(jnp.isfinite(g)))
        check_grads(lambda a, n: lob(a, n)[1:], (alpha, n), order=2, modes=("fwd", "rev"), eps=EPS)
