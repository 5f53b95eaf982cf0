"""Command line: ``sfs-jax fit | render | integrate | rig | calibrate``.

    sfs-jax fit CONFIG.yaml [--set key.sub=value ...] [--out DIR] [--overwrite] [--verbose] [--quiet]
    sfs-jax fit --demo [--out DIR]          (the packaged demo: a generated scene)
    sfs-jax fit-batch CONFIG.yaml... --out DIR [--set ...] [--overwrite]   (one folder per config)
    sfs-jax render CONFIG.yaml --out DIR [--set ...] [--overwrite]
    sfs-jax integrate NORMALS [--mask MASK] [--K K.txt] --out DIR [--method ...] [--overwrite]
    sfs-jax rig RIG.yaml [--out DIR] [--overwrite]
    sfs-jax calibrate response CONFIG.yaml [--set ...] [--out DIR] [--overwrite]
    sfs-jax --version                        (also: python -m sfs_jax ...)

Errors in the input (config keys and values, files, shapes: :class:`sfs_jax.errors.InputError`
and the fit's :class:`~sfs_jax.fitting.stages.FitError`) print one line naming the problem and
the fix, and exit with status 2; nothing is written.  Any other exception is a bug: its traceback
is shown, with a line asking for a report.  SIGINT exits 130 and SIGTERM 143, at any phase, with
the partly written output folder removed.

Messages go through :mod:`logging` (logger ``sfs_jax``): results to stdout, warnings to stderr;
``--quiet`` keeps warnings and errors only.

This module parses the command line and reads and checks the config (or rig file) and the
output folder without importing JAX, so that ``--help`` and input errors answer at once; the
commands themselves (:mod:`sfs_jax.apps.commands`) are imported only then.
"""

from __future__ import annotations

import argparse
import logging
import sys
import traceback
from pathlib import Path

from .. import __version__
from ..config import DEMO_CONFIG, ConfigError, load_config
from ..errors import InputError
from ..outputs.folder import check_output_dir, remove_partial_outputs
from .rig.schema import load_rig

__all__ = ["main", "build_parser", "setup_logging", "BUG_REPORT"]

#: what follows the traceback of an exception that is not an input error
BUG_REPORT = (
    "sfs-jax: this is a bug, not a problem with your input: please report it with the command, "
    "the config and the traceback above"
)
#: input problems found by the operating system while checking the output folder
_PATH_ERRORS = (FileExistsError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)

log = logging.getLogger("sfs_jax")


def _load(args):
    cfg = load_config(args.config, args.set)
    if getattr(args, "out", None):
        cfg.output.dir = args.out
    if getattr(args, "overwrite", False):
        cfg.output.overwrite = True
    return cfg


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
    if args.demo == (args.config is not None):
        raise ConfigError("give a config file or --demo (the packaged demo scene), not both or neither")
    if args.demo:
        args.config = str(DEMO_CONFIG)
        args.out = args.out or "runs/demo"
    cfg = _load(args)
    out = Path(cfg.output.dir)
    check_output_dir(out, cfg.output.overwrite)
    return _run("fit", args, cfg, out)


def cmd_fit_batch(args) -> int:
    """Several configs fitted as a batch: one sub-folder of ``--out`` per config file stem."""
    stems = [Path(c).stem for c in args.configs]
    twice = sorted({s for s in stems if stems.count(s) > 1})
    if twice:
        raise ConfigError(f"fit-batch: configs named {', '.join(twice)} twice (their folders would clash): rename one")
    cfgs = [load_config(c, args.set) for c in args.configs]
    for c in cfgs:
        c.output.overwrite = args.overwrite
    out = Path(args.out)
    check_output_dir(out, args.overwrite)
    return _run("fit_batch_configs", args, cfgs, out)


def cmd_render(args) -> int:
    cfg = _load(args)
    out = Path(cfg.output.dir)
    check_output_dir(out, cfg.output.overwrite)
    return _run("render_images", args, cfg, out)


def cmd_integrate(args) -> int:
    out = Path(args.out)
    check_output_dir(out, args.overwrite)
    return _run("integrate", args, out)


def cmd_rig(args) -> int:
    rig = load_rig(args.config)
    out = Path(args.out)
    check_output_dir(out, args.overwrite)
    return _run("rig", args, rig, out)


def cmd_calibrate_response(args) -> int:
    """The response exponent g (``data.gamma``) from the config's images of a matte sphere."""
    cfg = _load(args)
    out = Path(args.out)
    check_output_dir(out, args.overwrite)
    return _run("calibrate_response", args, cfg, out)


def _common(p: argparse.ArgumentParser, out_default: str | None = None, overrides: bool = True):
    """The options every command takes: --set, --out, --overwrite, --quiet."""
    if overrides:
        p.add_argument(
            "--set",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="override a config key, value in YAML (repeatable; list items by index: fit.stages.0.max_steps=3)",
        )
    if out_default is None:
        p.add_argument("--out", required=True, help="output folder")
    else:
        p.add_argument(
            "--out", default=out_default or None, help=f"output folder (default: {out_default or 'output.dir'})"
        )
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("-q", "--quiet", action="store_true", help="print warnings and errors only")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sfs-jax", description="Shape from shading and photometric stereo in JAX.")
    p.add_argument("--version", action="version", version=f"sfs-jax {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    f = sub.add_parser("fit", help="fit depth, albedo, material and lights to a config's images")
    f.add_argument("config", nargs="?", help="YAML config (see configs/fit/); or --demo")
    f.add_argument("--demo", action="store_true", help="fit the packaged demo scene (a generated 64x64 heightfield)")
    _common(f, out_default="")
    f.add_argument("--verbose", action="store_true", help="print every LM step")
    f.set_defaults(fn=cmd_fit)

    b = sub.add_parser("fit-batch", help="fit several configs as a batch: one folder each and a summary table")
    b.add_argument("configs", nargs="+", metavar="CONFIG", help="YAML configs (one capture each)")
    _common(b)
    b.set_defaults(fn=cmd_fit_batch)

    r = sub.add_parser("render", help="render a config's scene to DIR/images.npy")
    r.add_argument("config", help="YAML config whose data and model are rendered")
    _common(r)
    r.set_defaults(fn=cmd_render)

    g = sub.add_parser("integrate", help="integrate a normal map (PNG or .npy) to depth")
    g.add_argument("normals", help="normal map: PNG (RGB = (n + 1) / 2) or .npy (H, W, 3)")
    g.add_argument("--mask", help="mask image (default: the PNG's alpha, or the .npy's finite normals)")
    g.add_argument(
        "--K",
        help="intrinsics: 3x3 text, OpenCV YAML/XML or COLMAP cameras.txt; without it the normals are "
        "integrated orthographically",
    )
    g.add_argument(
        "--method",
        default="masked_poisson",
        choices=["masked_poisson", "poisson", "fft", "bilateral"],
        help="integrator (default: masked_poisson; bilateral keeps depth steps and writes discontinuities.png)",
    )
    g.add_argument(
        "--frame",
        default="opengl",
        choices=["opengl", "opencv"],
        help="axes of the normal map: opengl (x right, y up, z to the camera; the usual PNG) or opencv",
    )
    g.add_argument("--depth", type=float, help="median depth to scale the result to (perspective)")
    g.add_argument("--depth-gt", help="true depth (.npy/.npz) to report the error against")
    _common(g, overrides=False)
    g.set_defaults(fn=cmd_integrate)

    q = sub.add_parser(
        "rig", help="is a point light good enough for a rig? deviation maps, fit error, effective lights"
    )
    q.add_argument("config", help="rig YAML (see configs/rig/ring.yaml)")
    _common(q, out_default="runs/rig", overrides=False)
    q.set_defaults(fn=cmd_rig)

    c = sub.add_parser("calibrate", help="calibrate from a reference object (response: the camera-response exponent)")
    csub = c.add_subparsers(dest="what", required=True, metavar="WHAT")
    cr = csub.add_parser(
        "response", help="fit data.gamma to a config's images of a matte sphere (normals from its mask)"
    )
    cr.add_argument("config", help="config whose data are the sphere (e.g. configs/fit/uw_gray.yaml)")
    _common(cr, out_default="runs/calibrate_response")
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


def setup_logging(quiet: bool = False) -> None:
    """Logger ``sfs_jax``: plain messages, info to stdout, warnings and errors to stderr."""
    log.setLevel(logging.WARNING if quiet else logging.INFO)
    log.propagate = False
    for h in list(log.handlers):
        log.removeHandler(h)
    out = logging.StreamHandler(sys.stdout)
    out.addFilter(lambda r: r.levelno < logging.WARNING)
    err = logging.StreamHandler(sys.stderr)
    err.setLevel(logging.WARNING)
    out.setFormatter(logging.Formatter("%(message)s"))
    err.setFormatter(logging.Formatter("warning: %(message)s"))  # the logger's errors are raised, not logged
    for h in (out, err):
        log.addHandler(h)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(getattr(args, "quiet", False))
    try:
        return args.fn(args)
    except (InputError, *_PATH_ERRORS) as e:
        return _fail(args.command, e)
    except KeyboardInterrupt:
        remove_partial_outputs()
        print("sfs-jax: interrupted; nothing was written", file=sys.stderr)
        return 130
    except Exception:
        traceback.print_exc()
        print(BUG_REPORT, file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
