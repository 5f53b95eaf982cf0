"""The command line: real runs on tiny scenes, and one-line errors with nothing written."""

import json

import numpy as np
import pytest

from sfs_jax.apps.cli import main
from sfs_jax.config import DEMO_CONFIG

TINY = [
    "--set",
    "data.size=16",
    "--set",
    "data.num_lights=4",
    "--set",
    "fit.max_steps=4",
    "--set",
    "loss.data=l2",
    "--set",
    "fit.multigrid=0",
    "--set",
    "fit.baseline_iterations=1",
]


@pytest.fixture()
def demo(tmp_path):

    return str(DEMO_CONFIG)


def test_fit_writes_outputs_and_refuses_existing(demo, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["fit", demo, "--out", str(out), *TINY]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert {"metrics", "timing", "steps", "model"} <= set(rep)
    assert rep["model"]["light"] == "point" and rep["model"]["reflectance"] == "lambert"
    for f in (
        "depth.npy",
        "normals.npy",
        "albedo.npy",
        "specular.npy",
        "lights.json",
        "normals.png",
        "depth.png",
        "albedo.png",
        "residuals.png",
        "mesh.ply",
        "config.yaml",
    ):
        assert (out / f).is_file(), f
    before = (out / "depth.npy").stat().st_mtime_ns
    assert main(["fit", demo, "--out", str(out), *TINY]) == 2
    assert "exists" in capsys.readouterr().err
    assert (out / "depth.npy").stat().st_mtime_ns == before


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--set", "fit.solvr=lm"], "unknown key 'fit.solvr'"),
        (["--set", "data.size=huge"], "data.size"),
        (["--set", "data.format=diligent", "--set", "data.path=/nonexistent/ball"], "not found"),
        (["--set", "fit.stages=[{free: [depth, light_radius]}]"], "light_radius"),
    ],
)
def test_fit_bad_input_is_one_line_and_writes_nothing(demo, tmp_path, capsys, extra, needle):
    out = tmp_path / "run"
    assert main(["fit", demo, "--out", str(out), *TINY, *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob(".run*"))


def test_missing_config(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err


def test_render_synthetic(demo, tmp_path):
    out = tmp_path / "r"
    assert main(["render", demo, "--out", str(out), "--set", "data.size=16", "--set", "data.num_lights=3"]) == 0
    im = np.load(out / "images.npy")
    assert im.shape == (3, 16, 16) and np.isfinite(im).all() and im.max() > 0


def test_integrate_round_trip(tmp_path):
    """A sphere's normals (.npy, OpenCV frame) integrate back to its depth."""
    import jax.numpy as jnp

    from sfs_jax.model.geometry import normals_from_depth
    from sfs_jax.synthetic import default_camera, sphere_depth

    cam = default_camera(48)
    s = sphere_depth(cam, 48, 48)
    n = np.asarray(normals_from_depth(cam, jnp.asarray(s.depth), jnp.asarray(s.mask)))
    np.save(tmp_path / "n.npy", np.where(s.mask[..., None], n, 0.0))
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "m.png", (s.mask * 255).astype(np.uint8))
    np.savetxt(tmp_path / "K.txt", np.asarray(cam.K))
    np.save(tmp_path / "gt.npy", s.depth)
    out = tmp_path / "int"
    assert (
        main(
            [
                "integrate",
                str(tmp_path / "n.npy"),
                "--mask",
                str(tmp_path / "m.png"),
                "--K",
                str(tmp_path / "K.txt"),
                "--frame",
                "opencv",
                "--depth-gt",
                str(tmp_path / "gt.npy"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    rep = json.loads((out / "report.json").read_text())
    depth_range = float(np.ptp(s.depth[s.mask]))
    assert rep["mean_abs_depth_error"] < 0.01 * depth_range
    assert (out / "mesh.ply").is_file() and (out / "depth.png").is_file()


def test_every_argument_has_help_and_version_answers(capsys):
    import argparse

    from sfs_jax import __version__
    from sfs_jax.apps.cli import build_parser

    def actions(parser):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for sub in a.choices.values():
                    yield from actions(sub)
            else:
                yield a

    missing = [a.dest for a in actions(build_parser()) if not a.help]
    assert missing == []
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"sfs-jax {__version__}"


def test_python_dash_m_runs_the_command_line():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "sfs_jax", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.startswith("sfs-jax ")
