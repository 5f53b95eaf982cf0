"""The Mitsuba loader, and the project's forward model against Mitsuba 3's renders.

The oracle checks render the *true* depth, albedo and lights with :func:`sfs_jax.model.render.render`
(finite-difference normals of the depth map) and with :func:`sfs_jax.model.render.shade_images` fed
Mitsuba's own normals, and compare both with ``images.npy`` over the pixels that carry a
residual (in the mask, light centre visible, full pixel coverage).
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_data_dir

from sfs_jax import lights as L
from sfs_jax.io.mitsuba import GL_TO_CV, load_mitsuba
from sfs_jax.model.camera import backproject, view_directions
from sfs_jax.model.render import SceneParams, render, shade_images
from sfs_jax.scene import DataError
from sfs_jax.synthetic import make_scene

POINT_SCENES = ["sphere_point_diffuse", "heightfield_point_diffuse", "heightfield_spot_diffuse"]


def mitsuba_dir(name):
    return shared_data_dir("mitsuba_dev", name)


def predictions(scene):
    """(images rendered from the depth map, images shaded with the true normals), (K, H, W)."""
    k = scene.num_images
    params = SceneParams(jnp.asarray(scene.truth.depth), scene.truth.material, scene.lights, jnp.ones(k))
    vis = jnp.asarray(scene.truth.visibility)
    from_depth = render(params, scene.camera, jnp.asarray(scene.mask), vis)
    X = backproject(scene.camera, jnp.asarray(scene.truth.depth))
    from_normals, _ = shade_images(
        X,
        jnp.asarray(scene.truth.normals),
        view_directions(scene.camera, X),
        scene.truth.material,
        scene.lights,
        jnp.ones(k),
        vis,
    )
    return np.asarray(from_depth), np.asarray(from_normals)


def rel_l2(pred, ref, sel):
    return float(np.linalg.norm(pred[sel] - ref[sel]) / np.linalg.norm(ref[sel]))


# --------------------------------------------------------------------------- a scene written here


def rotation(yaw, pitch, roll):
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    return Ry @ Rx @ Rz


def write_mitsuba(folder, scene, kind="point", c2w_rot=None, centre=(0.3, -0.2, 4.0), axes=None):
    """Write an OpenCV-frame scene in the mitsuba_dev layout, with an OpenGL camera posed by
    ``c2w_rot`` at ``centre`` (world = R·X_gl + C), intensities ×π."""
    folder.mkdir(parents=True, exist_ok=True)
    R = np.eye(3) if c2w_rot is None else c2w_rot
    C = np.asarray(centre, np.float64)
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R, C
    w2c = np.linalg.inv(c2w)
    k, h, w = scene.images.shape
    pos_cv = np.asarray(scene.lights.position, np.float64)
    entries = []
    for i in range(k):
        e = {
            "index": i,
            "type": kind,
            "position_world": (R @ (GL_TO_CV @ pos_cv[i]) + C).tolist(),
            "intensity": float(np.pi * np.asarray(scene.lights.intensity)[i]),
            "color": [1.0, 1.0, 1.0],
            "radius": 0.0,
        }
        if kind == "spot":
            e.update(direction_world=(R @ (GL_TO_CV @ axes[i])).tolist(), cutoff_deg=20.0, beam_width_deg=10.0)
        if kind == "sphere":
            e["radius"] = 0.5
        entries.append(e)
    cam = scene.camera
    J = {
        "name": "written_here",
        "camera": {
            "model": "pinhole",
            "width": w,
            "height": h,
            "fx": float(cam.fx),
            "fy": float(cam.fy),
            "cx": float(cam.cx),
            "cy": float(cam.cy),
            "cam_to_world": c2w.tolist(),
            "world_to_cam": w2c.tolist(),
        },
        "lights": entries,
        "bsdf": {"type": "diffuse"},
        "integrator": {"type": "direct"},
    }
    (folder / "scene.json").write_text(json.dumps(J))
    np.save(folder / "images.npy", scene.images.astype(np.float32))
    np.save(folder / "mask.npy", scene.mask)
    np.save(folder / "depth.npy", scene.truth.depth.astype(np.float32))
    np.save(folder / "normal.npy", (scene.truth.normals @ GL_TO_CV.T).astype(np.float32))
    np.save(folder / "albedo.npy", scene.truth.albedo.astype(np.float32))
    np.save(folder / "shadow.npy", np.zeros((k, h, w), bool))
    np.save(folder / "coverage.npy", scene.mask.astype(np.float32))
    return folder


@pytest.fixture
def written(tmp_path):
    scene = make_scene("sphere", size=24, num_lights=3, albedo="checker")
    return scene, write_mitsuba(tmp_path / "s", scene, c2w_rot=rotation(0.4, -0.3, 0.2))


def test_round_trip_through_a_rotated_camera(written):
    """World → camera with world_to_cam, OpenGL → OpenCV, intensity/π: the loaded scene has the
    lights, normals and albedo it was written with, and re-renders its images."""
    scene, folder = written
    got = load_mitsuba(folder)
    np.testing.assert_allclose(np.asarray(got.lights.position), np.asarray(scene.lights.position), atol=1e-5)
    np.testing.assert_allclose(np.asarray(got.lights.intensity), np.asarray(scene.lights.intensity), rtol=1e-6)
    np.testing.assert_allclose(got.truth.normals, scene.truth.normals, atol=1e-6)
    np.testing.assert_array_equal(got.truth.albedo, scene.truth.albedo)
    assert got.valid.shape == (3, 24, 24) and (got.valid == got.mask[None]).all()
    assert got.meta["generator"] == "mitsuba" and got.meta["light"] == "point"
    assert got.meta["intensity_scale"] == pytest.approx(1 / np.pi)
    from_depth, _ = predictions(got)
    np.testing.assert_allclose(from_depth, scene.images, rtol=1e-4, atol=1e-6)


def test_spot_and_sphere_emitters(tmp_path):
    scene = make_scene("sphere", size=16, num_lights=2, light_type="spot")
    axes = np.asarray(scene.lights.falloff.axis, np.float64)
    R = rotation(-0.5, 0.2, 0.1)
    got = load_mitsuba(write_mitsuba(tmp_path / "spot", scene, "spot", R, axes=axes))
    f = got.lights.falloff
    assert isinstance(f, L.BeamFalloff) and f.profile == "mitsuba"
    np.testing.assert_allclose(np.asarray(f.axis), axes, atol=1e-6)
    np.testing.assert_allclose(np.asarray(f.beam), np.radians(10.0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(f.cutoff), np.radians(20.0), rtol=1e-6)
    folder = write_mitsuba(tmp_path / "sphere", scene, "sphere", R)
    as_point = load_mitsuba(folder, point_lights=True)
    assert isinstance(as_point.lights, L.PointLight) and as_point.meta["light_as_rendered"] == "sphere"
    if hasattr(L, "SphereLight"):
        sph = load_mitsuba(folder)
        assert isinstance(sph.lights, L.SphereLight) and sph.meta["light_radius"] == 0.5
        np.testing.assert_allclose(np.asarray(sph.lights.radius), 0.5)


def test_bad_input_names_the_file_and_the_fix(written, tmp_path):
    scene, folder = written
    with pytest.raises(DataError, match="not found"):
        load_mitsuba(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="channels"):
        load_mitsuba(folder, channels="bgr")
    with pytest.raises(DataError, match="single-channel.*channels='mean'"):
        load_mitsuba(folder, channels="rgb")
    (folder / "shadow.npy").unlink()
    with pytest.raises(DataError, match="shadow.npy.*use_shadow_mask=False"):
        load_mitsuba(folder, use_shadow_mask=True)
    assert load_mitsuba(folder, use_shadow_mask=False).truth.visibility is None
    (folder / "images.npy").unlink()
    with pytest.raises(DataError, match="images.npy"):
        load_mitsuba(folder)
    (folder / "scene.json").write_text("{not json")
    with pytest.raises(DataError, match="scene.json.*JSON"):
        load_mitsuba(folder)


def test_colour_images_mean_or_rgb(written):
    scene, folder = written
    rgb = np.stack([scene.images, 0.5 * scene.images, 0.25 * scene.images], -1)
    np.save(folder / "images.npy", rgb.astype(np.float32))
    np.save(folder / "albedo.npy", np.stack([scene.truth.albedo] * 3, -1).astype(np.float32))
    grey = load_mitsuba(folder)
    np.testing.assert_allclose(grey.images, rgb.mean(-1), rtol=1e-6)
    colour = load_mitsuba(folder, channels="rgb")
    assert colour.images.shape == (3, 24, 24, 3) and colour.truth.albedo.shape == (24, 24, 3)


# --------------------------------------------------------------------------- the oracle data


@pytest.mark.shared_data
def test_frames_of_the_oracle_data():
    folder = mitsuba_dir("sphere_point_diffuse")
    s = load_mitsuba(folder, use_shadow_mask=True, full_coverage_only=True)
    J = json.loads((folder / "scene.json").read_text())
    X = np.asarray(backproject(s.camera, jnp.asarray(s.truth.depth)))
    w2c = np.asarray(J["camera"]["world_to_cam"])
    pos = np.load(folder / "position.npy")
    X_from_world = (pos @ w2c[:3, :3].T + w2c[:3, 3]) @ GL_TO_CV.T
    np.testing.assert_allclose(X[s.mask], X_from_world[s.mask], atol=2e-5)
    assert (np.sum(s.truth.normals[s.mask] * X[s.mask], -1) < 0).all()  # facing the camera
    np.testing.assert_allclose(np.linalg.norm(s.truth.normals[s.mask], axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(s.lights.position)[0], GL_TO_CV @ J["lights"][0]["position_cam"], atol=1e-6)
    shadow, cov = np.load(folder / "shadow.npy"), np.load(folder / "coverage.npy")
    assert not (s.valid & shadow).any() and not (s.valid & (cov < 1)[None]).any()
    assert s.valid.sum() > 0.8 * (s.mask[None] & ~shadow).sum()
    np.testing.assert_allclose(s.truth.albedo[s.mask], 0.6, atol=1e-6)


@pytest.mark.shared_data
@pytest.mark.parametrize("name", POINT_SCENES)
def test_point_and_spot_model_reproduces_mitsuba(name):
    """Relative L2 ≤ 1% over the valid pixels; Mitsuba's pixel averaging (64 spp box filter
    against our pixel-centre model) accounts for 0.2–0.7%."""
    s = load_mitsuba(mitsuba_dir(name), use_shadow_mask=True, full_coverage_only=True)
    from_depth, from_normals = predictions(s)
    e_depth, e_normals = rel_l2(from_depth, s.images, s.valid), rel_l2(from_normals, s.images, s.valid)
    print(
        f"\n{name}: relative L2 {e_depth:.4f} (normals from depth), {e_normals:.4f} (true normals), {int(s.valid.sum())} values"
    )
    assert e_normals <= 0.01
    assert e_depth <= 0.01


@pytest.mark.shared_data
def test_silhouette_pixels_are_reproduced_with_their_coverage():
    """Over the whole mask, silhouette pixels included: the partly covered pixels are most of
    the forward model's error (2.8 % relative L2), and rendering with their coverage (an alpha
    matte: ground truth here, a forward-model check) brings it under 1.5 %.  A fit needs no
    coverage: a per-pixel albedo absorbs it (coverage scales every image of a pixel alike),
    and with the least-squares albedo of each pixel the error is under 1 % as well."""
    s = load_mitsuba(mitsuba_dir("sphere_point_diffuse"), use_shadow_mask=True)
    cov = s.truth.coverage
    assert (cov[s.mask] < 1).any()
    params = SceneParams(jnp.asarray(s.truth.depth), s.truth.material, s.lights, jnp.ones(s.num_images))
    vis, mask = jnp.asarray(s.truth.visibility), jnp.asarray(s.mask)
    plain = np.asarray(render(params, s.camera, mask, vis))
    covered = np.asarray(render(params, s.camera, mask, vis, coverage=jnp.asarray(cov)))
    assert rel_l2(plain, s.images, s.valid) > 0.02
    assert rel_l2(covered, s.images, s.valid) <= 0.015
    w = s.valid.astype(np.float64)
    scale = (w * plain * s.images).sum(0) / np.maximum((w * plain * plain).sum(0), 1e-30)
    assert rel_l2(scale[None] * plain, s.images, s.valid) <= 0.01


@pytest.mark.shared_data
def test_sphere_light_beats_the_point_model_in_the_terminator_band():
    """Where the light is partly below the horizon (0 < cos ω < R/r) the point model is off by a
    median ~7%; Snyder's sphere-light closed form has no bias there (ratio of sums ≈ 1) and only
    Monte Carlo noise is left.  Where the whole sphere is above the horizon both are exact."""
    if not hasattr(L, "SphereLight"):
        pytest.skip("lights.SphereLight not in this version")
    folder = mitsuba_dir("sphere_area_r0.3")
    truth_masks = dict(use_shadow_mask=True, full_coverage_only=True)  # the renderer's valid pixels
    sphere, point = load_mitsuba(folder, **truth_masks), load_mitsuba(folder, point_lights=True, **truth_masks)
    img = sphere.images
    X = np.asarray(backproject(sphere.camera, jnp.asarray(sphere.truth.depth)), np.float64)
    d = np.asarray(sphere.lights.position, np.float64)[:, None, None] - X[None]
    r = np.linalg.norm(d, axis=-1)
    cos_w = np.sum(d / r[..., None] * sphere.truth.normals[None], -1)
    R = np.asarray(sphere.lights.radius)[:, None, None]
    band = sphere.valid & (cos_w < R / r)
    above = sphere.valid & (cos_w >= R / r)
    assert band.sum() > 5000
    out = {}
    for label, sc in (("sphere", sphere), ("point", point)):
        for how, pred in zip(("the depth map", "true normals"), predictions(sc)):
            rel = np.abs(pred - img) / np.where(img > 0, img, np.inf)
            out[label, how] = (
                float(np.median(rel[band])),
                float(img[band].sum() / pred[band].sum()),
                rel_l2(pred, img, above),
            )
            print(
                f"\nsphere_area_r0.3 {label} model, {how}: band median rel {out[label, how][0]:.4f}, "
                f"band sum(image)/sum(model) {out[label, how][1]:.4f}, fully-above rel L2 {out[label, how][2]:.4f}"
            )
    for how in ("the depth map", "true normals"):
        med_s, ratio_s, above_s = out["sphere", how]
        med_p, ratio_p, above_p = out["point", how]
        assert med_p > 0.03
        assert med_s < 0.6 * med_p
        assert abs(ratio_s - 1) < 0.01 < abs(ratio_p - 1) - 0.03
        assert above_s == pytest.approx(above_p, rel=1e-3)  # the same model where nothing is clipped
    # point lights at the same centres: the point model matches Mitsuba's point render
    pts = np.load(folder / "images_point.npy")
    e_depth, e_normals = (rel_l2(p, pts, point.valid) for p in predictions(point))
    print(
        f"\nsphere_area_r0.3 images_point.npy vs point model: relative L2 {e_depth:.4f} (depth), {e_normals:.4f} (normals)"
    )
    assert e_depth <= 0.01 and e_normals <= 0.01
