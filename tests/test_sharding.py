"""``fit.devices``: one fit laid out by image rows over forced CPU devices equals the one-device
fit; the device count asked for is checked; which axis of an array holds the image rows."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from sfs_jax.config import config_from_dict
from sfs_jax.errors import InputError
from sfs_jax.fitting.sharding import device_count, row_axis, row_mesh

#: the fit in a process of 4 forced CPU devices: 1 device, then 4 (float64: a float32 fit's depth
#: moves by ~1e-4 on one rounding of its images, tests/test_batch.py)
SCRIPT = textwrap.dedent(
    """
    import json, jax, numpy as np
    from sfs_jax.config import config_from_dict
    from sfs_jax.fitting import fit_scene
    from sfs_jax.synthetic import make_scene

    scene = make_scene(scene="heightfield", size=16, num_lights=6, albedo="blobs", seed=0, noise=0.01)
    out, lines = {}, []
    with jax.enable_x64(True):
        for d in (1, 4):
            cfg = config_from_dict({"data": {"size": 16}, "fit": {"max_steps": 30, "dtype": "float64", "devices": d},
                                    "loss": {"data": "l2"}})
            out[d] = fit_scene(scene, cfg, log=lines.append)
    a, b = out[1], out[4]
    print(json.dumps({"devices": jax.device_count(),
                      "rel": float(np.max(np.abs(a.depth - b.depth) / np.abs(a.depth))),
                      "steps": [[s.steps for s in r.stages] for r in (a, b)],
                      "lines": lines}))
    """
)


@pytest.mark.slow
def test_four_devices_give_the_one_device_fit():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    done = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-3000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["devices"] == 4
    assert got["rel"] <= 1e-5, got
    assert got["steps"][0] == got["steps"][1]
    assert any("4 devices" in line for line in got["lines"])  # the sharded solve ran


def test_more_devices_than_there_are_is_refused_in_one_line():
    cfg = config_from_dict({"data": {"size": 16}, "fit": {"devices": 64}})
    with pytest.raises(InputError, match="fit.devices: 64 but JAX sees 1"):
        device_count(cfg)
    assert device_count(config_from_dict({"data": {"size": 16}, "fit": {"devices": "auto"}})) == 1
    assert row_mesh(1) is None


def test_the_row_axis_is_the_first_pair_matching_the_grid():
    assert row_axis((6, 30, 40), (30, 40)) == 1
    assert row_axis((30, 40, 3), (30, 40)) == 0
    assert row_axis((30, 30, 40), (30, 40)) == 1
    assert row_axis((6, 3), (30, 40)) is None
