"""The bad-input catalogue: one row per case a user can get wrong (config, ``--set``, files,
shapes, values, the output path), each answered by exit status 2, one line on stderr that names
the problem, and nothing written.  ``docs/bad_input.md`` is the table of these classes.

Each row builds its input in a fresh folder from a small, good folder capture (a sphere under
four directional lights, 16-bit PNGs, ``mask.png``, ``lights.yaml``) and runs ``sfs-jax`` in
this process.  None of them reaches a compile: every one is refused before the fit starts.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import yaml

from sfs_jax.apps.cli import main
from sfs_jax.config import DEMO_CONFIG
from sfs_jax.synthetic import make_scene

DEMO = str(DEMO_CONFIG)


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """A good folder capture, and configs that fit it."""
    root = tmp_path_factory.mktemp("good")
    scene = make_scene(scene="sphere", size=16, num_lights=4, light_type="directional", seed=0)
    cap = root / "capture"
    cap.mkdir()
    names = []
    for k, im in enumerate(np.asarray(scene.images)):
        name = f"img_{k:02d}.png"
        iio.imwrite(cap / name, np.round(np.clip(im / im.max(), 0, 1) * 65535).astype(np.uint16))
        names.append(name)
    iio.imwrite(cap / "mask.png", (np.asarray(scene.mask) * 255).astype(np.uint8))
    dirs = np.asarray(scene.lights.direction).tolist()
    (cap / "lights.yaml").write_text(
        yaml.safe_dump({"images": names, "mask": "mask.png", "lights": [{"direction": d} for d in dirs]})
    )
    (root / "fit.yaml").write_text(
        yaml.safe_dump({"data": {"format": "folder", "path": str(cap)}, "model": {"light": "directional"}})
    )
    n = np.zeros((16, 16, 3))
    n[..., 2] = -1.0
    np.save(root / "normals.npy", n)
    (root / "rig.yaml").write_text((Path(DEMO).parents[2] / "configs" / "rig" / "ring.yaml").read_text())
    return root


def copy_capture(good: Path, tmp: Path) -> Path:
    """A copy of the good capture to spoil."""
    cap = tmp / "capture"
    shutil.copytree(good / "capture", cap)
    return cap


def folder_config(tmp: Path, cap: Path, **data) -> str:
    path = tmp / "fit.yaml"
    path.write_text(yaml.safe_dump({"data": {"format": "folder", "path": str(cap), **data}}))
    return str(path)


def write_config(tmp: Path, text: str | bytes, name: str = "c.yaml") -> str:
    path = tmp / name
    (path.write_bytes if isinstance(text, bytes) else path.write_text)(text)
    return str(path)


def edit_lights(cap: Path, fn) -> None:
    doc = yaml.safe_load((cap / "lights.yaml").read_text())
    fn(doc)
    (cap / "lights.yaml").write_text(yaml.safe_dump(doc))


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def fit_cmd(config: str, *extra: str) -> list[str]:
    return ["fit", config, *extra]


# --------------------------------------------------------------------------- rows
# Each builder: (good, tmp) -> argv (without --out, added for commands that take it).


def _set(*items):
    return lambda g, t: fit_cmd(DEMO, *[a for i in items for a in ("--set", i)])


def _yaml(text):
    return lambda g, t: fit_cmd(write_config(t, text))


def _folder(spoil, **data):
    def build(g, t):
        cap = copy_capture(g, t)
        spoil(cap)
        return fit_cmd(folder_config(t, cap, **data))

    return build


def _lights(fn):
    return _folder(lambda cap: edit_lights(cap, fn))


def _integrate(*args, setup=None):
    def build(g, t):
        if setup is not None:
            setup(g, t)
        return ["integrate", *[a.format(good=g, tmp=t) for a in args]]

    return build


def _rig(text_fn):
    def build(g, t):
        doc = yaml.safe_load((g / "rig.yaml").read_text())
        text_fn(doc)
        return ["rig", write_config(t, yaml.safe_dump(doc), "rig.yaml")]

    return build


def _set_light(key, value):
    def fn(doc):
        doc["lights"][1][key] = value

    return fn


def _np(t: Path, name: str, a) -> str:
    np.save(t / name, a)
    return str(t / name)


def _black(cap: Path):
    for p in cap.glob("img_*.png"):
        iio.imwrite(p, np.zeros((16, 16), np.uint16))


def _white(cap: Path):
    for p in cap.glob("img_*.png"):
        iio.imwrite(p, np.full((16, 16), 65535, np.uint16))


def _empty_mask(cap: Path):
    iio.imwrite(cap / "mask.png", np.zeros((16, 16), np.uint8))


def _small_mask(cap: Path):
    iio.imwrite(cap / "mask.png", np.full((12, 16), 255, np.uint8))


def _other_size(cap: Path):
    iio.imwrite(cap / "img_02.png", np.zeros((20, 16), np.uint16))


def _flip_lights(doc):
    for light in doc["lights"]:
        light["direction"] = [-light["direction"][0], -light["direction"][1], -light["direction"][2]]


ROWS = [
    # --- the config file
    ("config missing", lambda g, t: fit_cmd(str(t / "nope.yaml")), "not found"),
    ("config empty", _yaml(""), "empty"),
    ("config a list", _yaml("- data\n- fit\n"), "mapping"),
    ("config YAML syntax", _yaml("data:\n  size: [1, 2\nfit: {}\n"), "line"),
    ("config binary", _yaml(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe"), "c.yaml"),
    ("unknown section", _yaml("fitt: {max_steps: 3}\n"), "unknown key 'fitt'"),
    ("unknown key", _yaml("fit: {maxsteps: 3}\n"), "unknown key 'fit.maxsteps'"),
    ("renamed data.light", _yaml("data: {light: point}\n"), "renamed data.light_type"),
    ("renamed fit.method", _yaml("fit: {method: lm}\n"), "renamed fit.refine"),
    ("unknown format", _yaml("data: {format: exr_stack}\n"), "data.format must be one of"),
    ("key of another format", _yaml("data: {format: synthetic, gamma: 2.2}\n"), "not an option of format"),
    ("size negative", _yaml("data: {size: -4}\n"), "data.size"),
    ("size a word", _yaml("data: {size: big}\n"), "data.size"),
    ("size too large", _yaml("data: {size: 100000}\n"), "data.size"),
    ("num_lights zero", _yaml("data: {num_lights: 0}\n"), "data.num_lights"),
    ("model light unknown", _yaml("model: {light: laser}\n"), "model.light"),
    ("reflectance unknown", _yaml("model: {reflectance: cook_torrance}\n"), "model.reflectance"),
    ("solver unknown", _yaml("fit: {solver: adam}\n"), "fit.solver"),
    ("max_steps zero", _yaml("fit: {max_steps: 0}\n"), "fit.max_steps"),
    ("lambda0 inf", _yaml("fit: {lambda0: .inf}\n"), "fit.lambda0: Input should be a finite number"),
    ("noise inf", _yaml("data: {noise: .inf}\n"), "data.noise: Input should be a finite number"),
    ("light_distance inf", _yaml("data: {light_distance: .inf}\n"), "data.light_distance"),
    ("camera cx nan", _yaml("camera: {cx: .nan}\n"), "camera.cx: Input should be a finite number"),
    ("lambda_depth inf", _yaml("loss: {lambda_depth: .inf}\n"), "loss.lambda_depth"),
    ("eta zero", _yaml("loss: {eta: 0}\n"), "loss.eta"),
    ("eta negative", _yaml("loss: {eta: -0.1}\n"), "loss.eta"),
    ("gamma negative", _yaml("data: {format: folder, path: ., gamma: -1}\n"), "data.gamma"),
    ("gamma and response", _yaml("data: {format: folder, path: ., gamma: 2.2, response: r.txt}\n"), "not both"),
    ("loaded data without path", _yaml("data: {format: diligent}\n"), "data.path is required"),
    ("uw without object", _yaml("data: {format: uw_psm, path: .}\n"), "data.object is required"),
    ("bare YAML on", _yaml("loss: {gnc: on}\n"), "quote"),
    ("stages with auto", _yaml("model: {light: auto}\nfit: {stages: [{name: a}]}\n"), "auto"),
    ("free variable unknown", _yaml("fit: {stages: [{free: [depth, colour]}]}\n"), "colour"),
    ("anneal_lambda rising", _yaml("loss: {anneal_lambda: [0.1, 1.0]}\n"), "non-increasing"),
    ("depth_prior no source", _yaml("depth_prior: {weight: 3}\n"), "exactly one of path"),
    ("data path missing", _yaml("data: {format: folder, path: /nonexistent/capture}\n"), "not found"),
    # --- --set
    ("--set without =", _set("fit.max_steps"), "expected key.sub=value"),
    ("--set bad YAML", _set("data.size=[1"), "--set"),
    ("--set unknown key", _set("fit.solvr=lm"), "unknown key 'fit.solvr'"),
    ("--set bad value", _set("data.size=huge"), "--set"),
    ("--set index out of range", _set("fit.stages=[{name: a}]", "fit.stages.3.max_steps=2"), "fit.stages"),
    ("--set inf", _set("fit.lambda0=.inf"), "finite"),
    # --- the command line
    ("fit and --demo", lambda g, t: ["fit", DEMO, "--demo"], "not both"),
    ("neither config nor --demo", lambda g, t: ["fit"], "--demo"),
    # --- data files
    ("no light file", _folder(lambda cap: (cap / "lights.yaml").unlink()), "light"),
    ("light intensity a word", _lights(_set_light("intensity", "abc")), "intensity"),
    ("light direction a word", _lights(_set_light("direction", "up")), "direction"),
    ("light direction zero", _lights(_set_light("direction", [0.0, 0.0, 0.0])), "direction"),
    ("fewer lights than images", _lights(lambda doc: doc["lights"].pop()), "lights"),
    ("image listed but missing", _folder(lambda cap: (cap / "img_01.png").unlink()), "img_01.png"),
    ("truncated 16-bit PNG", _folder(lambda cap: truncate(cap / "img_01.png")), "img_01.png"),
    ("truncated mask", _folder(lambda cap: truncate(cap / "mask.png")), "mask.png"),
    ("images of two sizes", _folder(_other_size), "img_02.png"),
    ("mask of another size", _folder(_small_mask), "mask"),
    ("mask empty", _folder(_empty_mask), "no pixels"),
    ("images all zero", _folder(_black), "all zero"),
    ("images all saturated", _folder(_white), "one value"),
    ("lights on the far side", _lights(_flip_lights), "far side"),
    ("image is text", _folder(lambda cap: (cap / "img_00.png").write_text("not an image")), "img_00.png"),
    (
        "depth prior not an array",
        lambda g, t: fit_cmd(
            write_config(t, f"depth_prior: {{path: {write_config(t, 'hello', 'd.npy')}}}\n"),
        ),
        "d.npy",
    ),
    (
        "depth prior wrong shape",
        lambda g, t: fit_cmd(write_config(t, f"depth_prior: {{path: {_np(t, 'd.npy', np.ones((5, 5)))}}}\n")),
        "d.npy",
    ),
    # --- integrate
    ("normals missing", _integrate("{tmp}/none.npy"), "not found"),
    (
        "normals wrong shape",
        _integrate("{tmp}/n2.npy", setup=lambda g, t: _np(t, "n2.npy", np.zeros((8, 8, 2)))),
        "(H, W, 3)",
    ),
    (
        "normals all NaN",
        _integrate("{tmp}/nn.npy", setup=lambda g, t: _np(t, "nn.npy", np.full((8, 8, 3), np.nan))),
        "nn.npy",
    ),
    ("integrate mask missing", _integrate("{good}/normals.npy", "--mask", "{tmp}/m.png"), "m.png"),
    (
        "integrate K malformed",
        _integrate(
            "{good}/normals.npy", "--K", "{tmp}/K.txt", setup=lambda g, t: write_config(t, "1 2\n3 4\n", "K.txt")
        ),
        "K.txt",
    ),
    ("depth-gt missing", _integrate("{good}/normals.npy", "--depth-gt", "{tmp}/gt.npy"), "gt.npy"),
    (
        "depth-gt wrong shape",
        _integrate("{good}/normals.npy", "--depth-gt", "{tmp}/gt.npy", setup=lambda g, t: _np(t, "gt.npy", np.ones(3))),
        "gt.npy",
    ),
    # --- rig
    ("rig file missing", lambda g, t: ["rig", str(t / "none.yaml")], "not found"),
    ("rig unknown key", _rig(lambda d: d["ring"].update(colour="red")), "colour"),
    ("rig light at NaN", _rig(lambda d: d["ring"].update(distance=float("nan"))), "ring.distance"),
    ("rig radius negative", _rig(lambda d: d["object"].update(radius=-1.0)), "object.radius"),
    # --- memory
    ("beyond memory", _set("data.size=4096", "data.num_lights=512"), "memory"),
    # --- calibrate and render
    ("calibrate a synthetic scene", lambda g, t: ["calibrate", "response", DEMO], "loaded images"),
    (
        "render truth without truth",
        lambda g, t: ["render", str(g / "fit.yaml"), "--set", "render.geometry=ground_truth"],
        "ground_truth",
    ),
]


def _nothing_written(tmp: Path, before: set[str]) -> list[str]:
    return sorted(p.name for p in tmp.iterdir() if p.name not in before)


@pytest.mark.parametrize("name, build, fragment", ROWS, ids=[r[0] for r in ROWS])
def test_bad_input_is_one_line_exit_2_and_nothing_written(name, build, fragment, good, tmp_path, capsys):
    argv = build(good, tmp_path)
    out = tmp_path / "out"
    if argv[0] == "calibrate" or argv[0] in ("fit", "render", "integrate", "rig"):
        argv = [*argv, "--out", str(out)]
    before = {p.name for p in tmp_path.iterdir()}
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, f"{name}: exit {code}, stderr: {err}"
    lines = [line for line in err.splitlines() if not line.startswith("warning:")]
    assert len(lines) == 1, f"{name}: expected one line, got {err!r}"
    assert fragment in lines[0], f"{name}: {fragment!r} not in {lines[0]!r}"
    assert lines[0].startswith("sfs-jax "), lines[0]
    assert _nothing_written(tmp_path, before) == [], f"{name}: wrote {_nothing_written(tmp_path, before)}"


def test_the_catalogue_has_at_least_60_rows():
    assert len(ROWS) >= 60 and len({r[0] for r in ROWS}) == len(ROWS)


# --------------------------------------------------------------------------- the output path


def test_output_that_exists_is_kept(good, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["fit", DEMO, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "exists" in err and "--overwrite" in err and len(err.splitlines()) == 1
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


@pytest.mark.parametrize("overwrite", [False, True])
def test_output_below_or_at_a_file_is_refused_before_loading(good, tmp_path, capsys, overwrite):
    afile = tmp_path / "afile"
    afile.write_text("data")
    target = afile if overwrite else afile / "a" / "b"
    argv = ["fit", DEMO, "--out", str(target)] + (["--overwrite"] if overwrite else [])
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "afile" in err and len(err.splitlines()) == 1
    assert afile.read_text() == "data" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_a_bug_is_a_traceback_and_a_report_request(monkeypatch, tmp_path, capsys):
    """An exception that is not an input error is not turned into a misleading one-liner."""
    from sfs_jax.apps import cli

    def broken(args):
        return np.zeros(3) + np.zeros(4)  # numpy's ValueError: a bug, not the user's input

    monkeypatch.setattr(cli, "cmd_fit", broken)  # build_parser binds the name when main runs
    assert main(["fit", DEMO, "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "this is a bug" in err


def test_report_lists_every_stage(tmp_path):
    """The report's termination is not 'successful' when an early stage hit its step limit."""
    out = tmp_path / "run"
    argv = ["fit", DEMO, "--out", str(out), "--set", "data.size=16", "--set", "data.num_lights=4"]
    assert main([*argv, "--set", "fit.max_steps=1", "--set", "fit.multigrid=0", "-q"]) == 0
    term = json.loads((out / "report.json").read_text())["termination"]
    assert term["per_stage"] and not term["converged"]


def test_a_whole_image_mask_runs_with_one_warning(good, tmp_path, caplog):
    """An all-true mask may run: the load warns once that the background is fitted too."""
    from sfs_jax.config import load_config
    from sfs_jax.io.load import load_scene

    cap = copy_capture(good, tmp_path)
    iio.imwrite(cap / "mask.png", np.full((16, 16), 255, np.uint8))
    with caplog.at_level("WARNING", logger="sfs_jax"):
        scene = load_scene(load_config(folder_config(tmp_path, cap)))
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert scene.mask.all() and len(warned) == 1 and "background is fitted as surface" in warned[0]
