"""Narrow Mitsuba spot lights (``mitsuba_dev/sphere_spot_narrow``: 10 spots, beam 8°, cutoff
16°, a Lambertian sphere): the beam profile against Mitsuba 3's, its gradients at the beam edge
and the cutoff, the least-squares start under a valid mask with holes, and a fit from a
user-measured working distance that reads no ground truth.

Mitsuba 3's profile (``src/emitters/spot.cpp``, ``falloff_curve``): f = 1 for θ ≤ beam,
(cutoff - θ)/(cutoff - beam) up to the cutoff, 0 beyond; θ the angle between the spot's axis and
the direction to the point.  On this scene every point of the sphere lies inside every cone
(θ ≤ 11.6°) and 64 % of the residuals sit on the linear ramp.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from test_lights import all_finite
from test_mitsuba import mitsuba_dir, predictions, rel_l2

from sfs_jax import lights as L
from sfs_jax.baselines import near_light_ps
from sfs_jax.config import config_from_dict
from sfs_jax.fitting import fit_scene
from sfs_jax.fitting.metrics import angular_error_deg
from sfs_jax.io.mitsuba import load_mitsuba
from sfs_jax.model.camera import backproject

SCENE = "sphere_spot_narrow"
BEAM, CUTOFF = np.radians(8.0), np.radians(16.0)
#: the camera-to-object distance a user would measure with a ruler (the camera sits 5 from the
#: sphere's centre; the true median depth is 4.21): the start's only scale information
WORKING_DISTANCE = 5.0


def mitsuba_falloff(theta, beam=BEAM, cutoff=CUTOFF):
    """Mitsuba 3's spot profile, as ``falloff_curve`` evaluates it."""
    c = np.cos(theta)
    ramp = (cutoff - np.arccos(np.clip(c, -1, 1))) / (cutoff - beam)
    return np.where(c > np.cos(cutoff), np.where(c >= np.cos(beam), 1.0, ramp), 0.0)


def _directions(theta):
    """Unit vectors l (from a point towards the light) with -l at angle θ from the axis (0, 0, 1)."""
    theta = np.asarray(theta, np.float64)
    return -jnp.asarray(np.stack([np.sin(theta), 0 * theta, np.cos(theta)], -1))


# --------------------------------------------------------------------------- the profile


def test_beam_profile_is_mitsubas(x64):
    """Equal to Mitsuba's formula away from the rounded corners; within corner/(4·(cutoff-beam))
    of it on them."""
    f = L.BeamFalloff([0.0, 0.0, 1.0], BEAM, CUTOFF)
    corner = float(f.corner)
    theta = np.linspace(0.0, CUTOFF + 0.05, 4001)
    got, want = np.asarray(f(_directions(theta))), mitsuba_falloff(theta)
    near = (np.abs(theta - BEAM) < corner) | (np.abs(theta - CUTOFF) < corner)
    np.testing.assert_allclose(got[~near], want[~near], atol=1e-12)
    assert np.max(np.abs(got - want)) <= corner / (4 * (CUTOFF - BEAM)) + 1e-12
    assert (got[theta >= CUTOFF + corner] == 0).all() and (got[theta <= BEAM - corner] == 1).all()


def test_beam_falloff_gradients_at_the_edge_and_the_cutoff(x64):
    """check_grads (order 1, fwd and rev, float64) of the profile and of a PointLight carrying
    it, with respect to the light position, the axis, the points, the beam width and the cutoff,
    at θ on and around the beam edge and the cutoff (inside and across the C1 corners) and
    beyond the cutoff; finite gradients at θ = 0, on the corner seams and at θ = π."""
    corner = 0.05 * (CUTOFF - BEAM)
    offsets = np.array([-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0]) * corner
    offsets = offsets + 1e-4 * corner  # off the seams θ = edge ± corner, where the 2nd derivative jumps
    theta = np.concatenate([BEAM + offsets, CUTOFF + offsets, [0.5 * (BEAM + CUTOFF), CUTOFF + 0.1]])
    X = 3.0 * jnp.asarray(np.stack([np.sin(theta), 0 * theta, np.cos(theta)], -1))

    def f(p, ax, x, beam, cutoff):
        fall = L.BeamFalloff(ax, beam, cutoff)
        n = jnp.broadcast_to(jnp.asarray([0.0, 0.0, -1.0]), x.shape)
        return jnp.concatenate([fall(L.to_light(p, x)[0]), L.PointLight(p, 2.0, falloff=fall).irradiance(x, n)])

    args = (jnp.zeros(3), jnp.asarray([0.0, 0.0, 1.0]), X, jnp.float64(BEAM), jnp.float64(CUTOFF))
    check_grads(jax.jit(f), args, order=1, modes=("fwd", "rev"), eps=1e-7)
    # exactly on the axis, on the four seams, at the edge and the cutoff themselves, behind
    seams = np.array([0.0, BEAM - corner, BEAM, BEAM + corner, CUTOFF - corner, CUTOFF, CUTOFF + corner, np.pi])
    Xs = 3.0 * jnp.asarray(np.stack([np.sin(seams), 0 * seams, np.cos(seams)], -1))
    g = jax.jacrev(f, argnums=(0, 1, 2, 3, 4))(args[0], args[1], Xs, args[3], args[4])
    assert all_finite(g)


# --------------------------------------------------------------------------- the oracle scene


@pytest.mark.shared_data
def test_render_of_the_true_depth_reproduces_mitsuba():
    """The project's render of the true depth (and the shading of Mitsuba's own normals) against
    images.npy inside the lit region (in the mask, full pixel coverage, light centre visible,
    image > 0), over all lights and per light (a wrong axis or frame shows in one light)."""
    folder = mitsuba_dir(SCENE)
    s = load_mitsuba(folder, use_shadow_mask=True, full_coverage_only=True)
    from_depth, from_normals = predictions(s)
    lit = s.valid & (s.images > 0)
    e_depth, e_normals = rel_l2(from_depth, s.images, lit), rel_l2(from_normals, s.images, lit)
    per_light = [rel_l2(from_normals[k], s.images[k], lit[k]) for k in range(s.num_images)]
    print(
        f"\n{SCENE}: relative L2 {e_depth:.4f} (normals from depth), {e_normals:.4f} (true normals), "
        f"worst light {max(per_light):.4f}, {int(lit.sum())} values"
    )
    assert e_normals <= 0.003  # measured 0.0025 (0.0020 with Mitsuba's sharp corners)
    assert max(per_light) <= 0.004
    assert e_depth <= 0.008  # measured 0.0066: finite-difference normals of the depth map


@pytest.mark.shared_data
def test_least_squares_start_survives_pixels_without_observations():
    """The renderer's shadow and coverage maps as the valid mask (a mask with holes, as
    saturation or a shadow threshold make): 183 silhouette pixels have no observation and fall
    back to a camera-facing normal, and the first rounds' normals at the rim come out grazing.
    The rounds must not throw the rim out of the spots' cones: with the integrator's default
    slope clamp they did (depths up to 1.5e4, 23.3° mean error; the fit from there 43.2°).
    Started at the true median depth: the distance is not what this checks."""
    s = load_mitsuba(mitsuba_dir(SCENE), use_shadow_mask=True, full_coverage_only=True)
    z0 = float(np.median(s.truth.depth[s.mask]))
    n, _, depth = near_light_ps(s.images, s.lights, s.camera, s.mask, z0, valid=s.valid)
    z = np.asarray(depth)[s.mask]
    err = angular_error_deg(np.asarray(n), s.truth.normals, s.mask)
    print(
        f"\nstart: mean {err.mean():.2f}°, median {np.median(err):.2f}°, depth {z.min():.3g}..{z.max():.3g} "
        f"(true {s.truth.depth[s.mask].min():.3g}..{s.truth.depth[s.mask].max():.3g})"
    )
    assert np.isfinite(z).all() and z.max() < 1.1 * s.truth.depth[s.mask].max()
    # measured 1.89° / 0.08°: the mean is the 183 unobserved silhouette pixels' fallback normals
    assert err.mean() < 2.5 and np.median(err) < 0.3
    X = backproject(s.camera, depth)
    f = jax.vmap(lambda li: li.falloff(li.specular_source(X)[0]))(s.lights)
    assert (np.asarray(f)[:, s.mask] > 0).all()  # every point inside every cone, as on the true sphere


@pytest.mark.shared_data
@pytest.mark.slow
def test_fit_with_the_spot_model_from_a_measured_distance():
    """End to end, no ground truth read by the fit: every masked pixel (no shadow or coverage
    map), the spot model (the loaded beam profile), a start at the ruler's 5.0 (the least-squares
    start is 7.05° off there, mostly its scale; measured: 0.273°, depth RMSE 0.0044)."""
    folder = mitsuba_dir(SCENE)
    s = load_mitsuba(folder, use_shadow_mask=False, full_coverage_only=False)
    cfg = config_from_dict(
        {
            "data": {"format": "mitsuba", "path": str(folder)},
            "model": {"light": "spot", "reflectance": "lambert"},
            "fit": {"refine": True, "init": "baseline", "init_depth": WORKING_DISTANCE, "max_steps": 40},
            "loss": {"data": "geman_mcclure", "eta": 0.05},
        }
    )
    res = fit_scene(s, cfg, log=None)
    m = res.metrics
    print(
        f"\n{SCENE}: fit mean {m['mean_angular_error_deg']:.3f}°, median {m['median_angular_error_deg']:.3f}°, "
        f"depth RMSE {m['depth_rmse']:.4g}"
    )
    assert res.model["light"] == "spot"
    assert m["mean_angular_error_deg"] <= 1.0
    assert m["depth_rel_rmse"] <= 0.01  # the scale found from the 1/r² and the cones, not the ruler
