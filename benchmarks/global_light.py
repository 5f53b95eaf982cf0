"""The interreflection term against a path tracer's global light.

    python benchmarks/global_light.py            # window radius × bounces, ~4 min on 2 cores
    python benchmarks/global_light.py --quick    # the fit's default (64 px, 2 bounces) and 127 px, 3

``../shared/data/mitsuba_dev/heightfield_interreflection`` is a dented heightfield (albedo 0.8)
path-traced with up to 16 bounces, and again with direct light only: ``images.npy −
images_direct.npy`` is the global light.  ``sfs_jax.model.interreflection_from_depth`` of the
true depth and albedo, lit by this package's own direct render of them (``direct: own``, what a
fit has) or by the renderer's direct images (``direct: mitsuba``), is compared with it over the
mask: relative L2 ‖G − G_mitsuba‖ / ‖G_mitsuba‖, and the least-squares scale of G onto it.

The reference carries the path tracer's Monte Carlo noise (64–128 samples a pixel).  Its size
is estimated by the part of the reference a Gaussian blur of σ px removes (the global light is
smooth), and each row also gives the relative L2 against the σ = 1 blurred reference: what the
term misses once most of that noise is set aside.  Writes ``benchmarks/results/global_light.json``;
needs ``../shared/data`` beside the clone.  A benchmark prints and saves; it asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT.parent / "shared" / "data" / "mitsuba_dev" / "heightfield_interreflection"
RESULTS = Path(__file__).parent / "results" / "global_light.json"

#: (window radius px, bounces, direct light): the fit's default first
FULL = [(64, 1, "own"), (64, 2, "own"), (64, 3, "own"), (64, 3, "mitsuba"), (127, 2, "own"), (127, 3, "own")]
QUICK = [(64, 2, "own"), (127, 3, "own")]


def relative_l2(a, b, mask) -> float:
    return float(np.linalg.norm((a - b)[:, mask]) / np.linalg.norm(b[:, mask]))


def blurred(images, sigma: float):
    return np.stack([gaussian_filter(x, sigma) for x in images])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two rows: the fit's default window and the whole image")
    args = ap.parse_args(argv)
    if not SCENE.is_dir():
        print(f"{SCENE} not found: this benchmark needs ../shared/data beside the clone", file=sys.stderr)
        return 2
    common.setup_jax()
    import jax.numpy as jnp

    from sfs_jax.io.mitsuba import load_mitsuba
    from sfs_jax.model.interreflection import interreflection_from_depth
    from sfs_jax.model.render import SceneParams, render

    started = common.now()
    scene = load_mitsuba(SCENE)
    truth, mask = scene.truth, np.asarray(scene.mask)
    k = scene.images.shape[0]
    own = np.asarray(
        render(
            SceneParams(jnp.asarray(truth.depth), truth.material, scene.lights, jnp.ones(k)),
            scene.camera,
            jnp.asarray(mask),
        )
    )
    direct = np.load(SCENE / "images_direct.npy")
    reference = np.load(SCENE / "images.npy") - direct
    smooth = blurred(reference, 1.0)
    noise = {f"{s:g}": relative_l2(blurred(reference, s), reference, mask) for s in (0.7, 1.0, 1.5)}
    print(f"direct render against the renderer's direct images: relative L2 {relative_l2(own, direct, mask):.4f}")
    print("share of the reference a Gaussian blur removes (its Monte Carlo noise, roughly): " + str(noise))
    rows = []
    for radius, bounces, light in QUICK if args.quick else FULL:
        t0 = time.perf_counter()
        G = np.asarray(
            interreflection_from_depth(
                scene.camera,
                jnp.asarray(truth.depth),
                jnp.asarray(mask),
                jnp.asarray(truth.albedo),
                jnp.asarray(own if light == "own" else direct),
                radius=radius,
                bounces=bounces,
            )
        )
        row = {
            "radius": radius,
            "bounces": bounces,
            "direct": light,
            "rel_l2": relative_l2(G, reference, mask),
            "rel_l2_vs_blurred": relative_l2(G, smooth, mask),
            "scale": float(np.sum(G[:, mask] * reference[:, mask]) / np.sum(G[:, mask] ** 2)),
            "seconds": time.perf_counter() - t0,
        }
        rows.append(row)
        print(
            f"  radius {radius:3d} px  bounces {bounces}  direct {light:<7}  relative L2 {row['rel_l2']:.4f}  "
            f"against the blurred reference {row['rel_l2_vs_blurred']:.4f}  scale {row['scale']:.3f}  "
            f"{row['seconds']:.0f} s",
            flush=True,
        )
    doc = {
        "benchmark": "global_light",
        "started": started,
        "machine": common.machine(),
        "scene": SCENE.name,
        "direct_render_rel_l2": relative_l2(own, direct, mask),
        "reference_noise_rel_l2": noise,
        "rows": rows,
    }
    common.write_json(RESULTS, doc)
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
