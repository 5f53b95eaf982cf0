"""Command line: ``sfs-jax fit | render | integrate | rig | calibrate``.

    sfs-jax fit CONFIG.yaml [--set key.sub=value ...] [--out DIR] [--overwrite] [--verbose]
    sfs-jax render CONFIG.yaml --out DIR [--set ...] [--overwrite]
    sfs-jax integrate NORMALS --mask MASK [--K K.txt] --out DIR [--method ...] [--overwrite]
    sfs-jax rig RIG.yaml [--out DIR] [--overwrite]
    sfs-jax calibrate response CONFIG.yaml [--set ...] [--out DIR] [--overwrite]

Errors in the input (config keys and values, files, shapes) print one line naming the problem
and the fix, and exit with status 2; nothing is written.

This module parses the command line and reads and checks the config (or rig file) and the
output folder without importing JAX, so that ``--help`` and input errors answer at once; the
commands themselves (:mod:`sfs_jax.apps.commands`) are imported only then.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..config import ConfigError, load_config
from .rig.schema import load_rig

__all__ = ["main", "build_parser"]


def _load(args):
    cfg = load_config(args.config, args.set)
    if getattr(args, "out", None):
        cfg.output.dir = args.out
    if getattr(args, "overwrite", False):
        cfg.output.overwrite = True
    return cfg


def _check_out(out: Path, overwrite: bool):
    if out.exists() and not overwrite:
        raise FileExistsError(f"output folder {out} exists: pass --overwrite or choose another --out")


def _fail(command: str, e: BaseException) -> int:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    print(f"sfs-jax {command}: error: {msg}", file=sys.stderr)
    return 2


def _run(name: str, args, *inputs) -> int:
    """Run command ``name`` of :mod:`sfs_jax.apps.commands` on its checked inputs."""
    # lazy: commands imports JAX and the fitter (5-6.5 s on 2 shared cores); without them --help
    # and a config error answer in 0.65-0.75 s
    from . import commands

    commands.setup_jax_cache()
    try:
        return getattr(commands, name)(args, *inputs)
    except commands.FitError as e:  # a fit without a finite energy: a line, not a traceback
        return _fail(args.command, e)


def cmd_fit(args) -> int:
    cfg = _load(args)
    out = Path(cfg.output.dir)
    _check_out(out, cfg.output.overwrite)
    return _run("fit", args, cfg, out)


def cmd_render(args) -> int:
    cfg = _load(args)
    out = Path(cfg.output.dir)
    _check_out(out, cfg.output.overwrite)
    return _run("render_images", args, cfg, out)


def cmd_integrate(args) -> int:
    out = Path(args.out)
    _check_out(out, args.overwrite)
    return _run("integrate", args, out)


def cmd_rig(args) -> int:
    rig = load_rig(args.config)
    out = Path(args.out)
    _check_out(out, args.overwrite)
    return _run("rig", args, rig, out)


def cmd_calibrate_response(args) -> int:
    """The response exponent g (``data.gamma``) from the config's images of a matte sphere."""
    cfg = _load(args)
    out = Path(args.out)
    _check_out(out, args.overwrite)
    return _run("calibrate_response", args, cfg, out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sfs-jax", description="Shape from shading and photometric stereo in JAX.")
    sub = p.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fit", help="fit depth, albedo, material and lights to a config's images")
    f.add_argument("config")
    f.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (YAML value)")
    f.add_argument("--out", help="output folder (default: output.dir)")
    f.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    f.add_argument("--verbose", action="store_true", help="print every LM step")
    f.set_defaults(fn=cmd_fit)

    r = sub.add_parser("render", help="render a config's scene to DIR/images.npy")
    r.add_argument("config")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    r.add_argument("--out", required=True)
    r.add_argument("--overwrite", action="store_true")
    r.set_defaults(fn=cmd_render)

    g = sub.add_parser("integrate", help="integrate a normal map (PNG or .npy) to depth")
    g.add_argument("normals")
    g.add_argument("--mask", help="mask image (default: pixels with a normal)")
    g.add_argument("--K", help="3x3 intrinsics (text); without it the normals are integrated orthographically")
    g.add_argument("--out", required=True)
    g.add_argument("--method", default="masked_poisson", choices=["masked_poisson", "poisson", "fft"])
    g.add_argument(
        "--frame",
        default="opengl",
        choices=["opengl", "opencv"],
        help="axes of the normal map: opengl (x right, y up, z to the camera; the usual PNG) or opencv",
    )
    g.add_argument("--depth", type=float, help="median depth to scale the result to (perspective)")
    g.add_argument("--depth-gt", help="true depth (.npy/.npz) to report the error against")
    g.add_argument("--overwrite", action="store_true")
    g.set_defaults(fn=cmd_integrate)

    q = sub.add_parser(
        "rig", help="is a point light good enough for a rig? deviation maps, fit error, effective lights"
    )
    q.add_argument("config", help="rig YAML (see configs/rig/ring.yaml)")
    q.add_argument("--out", default="runs/rig", help="output folder (default: runs/rig)")
    q.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    q.set_defaults(fn=cmd_rig)

    c = sub.add_parser("calibrate", help="calibrate from a reference object (response: the camera-response exponent)")
    csub = c.add_subparsers(dest="what", required=True)
    cr = csub.add_parser(
        "response", help="fit data.gamma to a config's images of a matte sphere (normals from its mask)"
    )
    cr.add_argument("config", help="config whose data are the sphere (e.g. configs/fit/uw_gray.yaml)")
    cr.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (YAML value)"
    )
    cr.add_argument(
        "--out", default="runs/calibrate_response", help="folder for response.json (default: runs/calibrate_response)"
    )
    cr.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    cr.add_argument("--min-cos", type=float, default=0.2, help="use pixels with n.l above this (default 0.2)")
    cr.add_argument("--erode", type=int, default=2, help="pixels taken off the mask's edge (default 2)")
    cr.add_argument(
        "--saturation",
        type=float,
        default=0.99,
        help="raw values at or above this are left out, unless data.saturation is set (default 0.99)",
    )
    cr.set_defaults(fn=cmd_calibrate_response)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    # ConfigError and sfs_jax.scene.DataError are ValueErrors; FitError is caught in _run
    except (ConfigError, FileExistsError, FileNotFoundError, ValueError) as e:
        return _fail(args.command, e)
    except KeyboardInterrupt:  # pragma: no cover
        print("sfs-jax: interrupted; nothing was written", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
