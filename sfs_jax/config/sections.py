"""The sections after ``data``: ``camera`` (overrides), ``model`` (light and reflectance
models), ``fit`` (start, refinement, solver, stages), ``loss`` (robust-loss and prior weights),
``depth_prior``, ``render`` and ``output``."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, field_validator, model_validator

from ..variables import ALL_VARS
from .base import StrictModel

__all__ = [
    "FREE_VARIABLES",
    "SOLVERS",
    "CameraConfig",
    "ModelConfig",
    "yaml_switch",
    "StageConfig",
    "FitConfig",
    "LossConfig",
    "DepthPriorConfig",
    "RenderConfig",
    "OutputConfig",
]

FREE_VARIABLES = ALL_VARS  # the fit variables of sfs_jax.energy (names from sfs_jax.variables)
SOLVERS = ("lm", "lm_generic", "gauss_newton", "dogleg", "jaxopt_lm", "scipy_trf")


class CameraConfig(StrictModel):
    """Overrides of the camera the data came with (synthetic: replaces the default camera)."""

    model: Literal["pinhole", "orthographic"] | None = None
    fx: float | None = Field(None, gt=0)
    fy: float | None = Field(None, gt=0)
    cx: float | None = None
    cy: float | None = None
    scale: float | None = Field(None, gt=0)


class ModelConfig(StrictModel):
    """``auto`` (light, reflectance) picks the simplest member of the family that predicts
    held-out images as well as a richer one (:mod:`sfs_jax.fitting.selection`)."""

    light: Literal["directional", "point", "spot", "sphere", "disc", "polygon", "data", "auto"] = "data"
    reflectance: Literal["lambert", "blinn_phong", "phong", "auto"] = "lambert"
    #: auto: a richer model is kept when it lowers the held-out error by more than this fraction
    min_improvement: float = Field(0.05, gt=0.0, lt=1.0)
    #: auto: every n-th image (from image 1) is held out while choosing (fewer than 4 images: none)
    held_out_every: int = Field(4, ge=2)
    #: auto: the light's direction may vary this much over the object before a point model is needed
    directional_tolerance_deg: float = Field(1.0, gt=0.0)
    #: uniform: one albedo (per channel) for the whole object; auto: chosen (uniform ⊂ per pixel)
    albedo: Literal["per_pixel", "uniform", "auto"] = "per_pixel"
    #: colour images: "rgb" an albedo per channel; "grey" one albedo for every channel (a grey
    #: object under white lights: the prediction is the same in each channel); auto: chosen
    #: (grey ⊂ RGB).  Grey images have one channel either way
    albedo_colour: Literal["rgb", "grey", "auto"] = "rgb"
    specular: Literal["global", "per_pixel"] = "global"
    #: one_bounce: alternate the fit with the interreflection of its depth and albedo (predict
    #: the global light, subtract it from the images, refit; docs/model.md, Rendering:
    #: interreflection); none: direct light only; auto: one_bounce where the direct fit's shape
    #: predicts a global light ≥ 1 % of the images and the refit lowers the image RMSE by ≥ 5 %
    interreflection: Literal["none", "one_bounce", "auto"] = "none"
    #: one_bounce: the window (pixels) within which patches exchange light
    interreflection_radius: int = Field(64, ge=1)
    #: one_bounce: bounces of the term (each lit by the last)
    interreflection_bounces: int = Field(2, ge=1)
    #: one_bounce: predict-subtract-refit rounds after the first fit
    interreflection_rounds: int = Field(2, ge=1)
    #: detect: find depth discontinuities (occluding steps) at the start, by bilateral normal
    #: integration of the least-squares normals, and keep every finite difference of the start,
    #: the fit and its outputs from spanning them (one-sided there; docs/model.md, Depth
    #: discontinuities; writes discontinuities.png); none: every neighbour pair is differenced
    discontinuities: Literal["none", "detect"] = "none"
    light_radius_init: float = Field(0.1, gt=0.0)
    shininess_init: float = Field(20.0, gt=0.0)
    specular_init: float = Field(0.1, ge=0.0)


def yaml_switch(v):
    """A switch of "auto"/"on"/"off": YAML 1.1 reads a bare ``on``/``off`` as true/false, which
    is refused with the quoted spelling (a boolean would read as either)."""
    if isinstance(v, bool):
        word = "on" if v else "off"
        raise ValueError(f'YAML reads a bare {word} as a boolean: write "{word}" in quotes (or auto)')
    return v


class StageConfig(StrictModel):
    name: str = "stage"
    free: list[str] = ["depth", "albedo"]
    loss: Literal["l2", "geman_mcclure"] = "l2"
    eta: float | None = Field(None, gt=0)
    lambda_albedo: float | None = Field(None, ge=0)
    lambda_specular: float | None = Field(None, ge=0)
    max_steps: int | None = Field(None, ge=1)
    solver: Literal[SOLVERS] | None = None  # type: ignore[valid-type]
    rounds: int = Field(1, ge=1)
    #: a robust stage preceded by stages at larger η (graduated non-convexity): "on", "off", or
    #: "auto" (when the fit so far leaves outliers; see ``loss.gnc``)
    gnc: Literal["auto", "on", "off"] = "off"

    @field_validator("gnc", mode="before")
    @classmethod
    def _yaml_switch(cls, v):
        return yaml_switch(v)

    @field_validator("free")
    @classmethod
    def _known(cls, v):
        bad = [x for x in v if x not in FREE_VARIABLES]
        if bad:
            raise ValueError(f"unknown free variable(s) {bad}; allowed: {list(FREE_VARIABLES)}")
        if not v:
            raise ValueError("a stage needs at least one free variable")
        return v


class FitConfig(StrictModel):
    #: refine the start (``init``) by the nonlinear least-squares fit (``solver``, ``stages``);
    #: false: the start is the result (with ``init: baseline``, least-squares photometric stereo
    #: and normal integration)
    refine: bool = True
    solver: Literal[SOLVERS] = "lm"  # type: ignore[valid-type]
    init: Literal["baseline", "plane", "truth"] = "baseline"
    init_depth: float | None = Field(None, gt=0)
    baseline_iterations: int = Field(5, ge=1)
    integrator: Literal["masked_poisson", "poisson", "fft"] = "masked_poisson"
    stages: list[StageConfig] | None = None
    max_steps: int = Field(40, ge=1)
    # LM stops when a step changes the variables by < atol + rtol·|y| (rms) and the cost by
    # < atol + rtol·cost.  rtol 1e-4 / atol 1e-5 had stopped a 16² fit early along the
    # depth-scale valley (depth RMSE 2e-3 instead of 1e-5), so the defaults stay strict; with the
    # least damping at 1e-12 (MIN_DAMPING) they end a noise-free 128² sphere in 15 steps
    # (benchmarks/tolerance.py measures the error against the tolerance)
    rtol: float = Field(1e-5, gt=0)
    atol: float = Field(1e-6, gt=0)
    #: off by default: 1e-4 failed issue 3's noise-free 128² heightfield depth target and a
    #: model-selection test.  The structured LM also stops once an accepted step lowers the cost by less than
    #: ftol·cost (0: never).  1e-4 ends noisy fits 2–4× sooner at the same error (0.5 % noise:
    #: demo 37 → 10 steps, 0.500° → 0.497°; 128² sphere 44 → 21, 0.599° both) and leaves a
    #: noise-free fit's precision alone (its cost keeps falling fast); 1e-3 stopped the 128²
    #: sphere at 0.72° (benchmarks/tolerance.py)
    ftol: float = Field(0.0, ge=0, lt=1)
    cg_steps: int = Field(20, ge=1)
    cg_rtol: float = Field(3e-3, gt=0)
    multigrid: int = Field(6, ge=0)
    lambda0: float = Field(1e-3, gt=0)
    log_depth: bool = True
    dtype: Literal["float32", "float64"] = "float32"
    shadow_threshold: float | None = Field(None, ge=0)
    #: coarser pyramid levels fitted first (each half the resolution of the next; 0: off)
    coarse_to_fine: int = Field(0, ge=0, le=6)
    #: devices one fit is laid out over, by image rows (``jax.sharding``; docs/scale.md): a
    #: number, or auto (every local device)
    devices: int | Literal["auto"] = 1
    #: overlapping tiles fitted as a batch, their depth offsets reconciled (docs/scale.md): a
    #: number of tiles per side, auto (tiles only where the whole image would not fit in memory),
    #: or none
    tiles: int | Literal["auto", "none"] = "none"
    #: tiles: the pixels each tile reaches into its neighbours on every side
    tile_overlap: int = Field(16, ge=2)

    @field_validator("devices", "tiles", mode="before")
    @classmethod
    def _positive_count(cls, v, info):
        if isinstance(v, bool) or (isinstance(v, int) and v < 1):
            raise ValueError(f"fit.{info.field_name} must be a whole number >= 1 or one of the words allowed, got {v}")
        return v


class LossConfig(StrictModel):
    data: Literal["l2", "geman_mcclure"] = "geman_mcclure"
    eta: float = Field(0.05, gt=0)
    lambda_albedo: float = Field(0.0, ge=0)
    eta_albedo: float | None = Field(None, gt=0)
    lambda_specular: float = Field(0.0, ge=0)
    eta_specular: float | None = Field(None, gt=0)
    lambda_depth: float = Field(0.0, ge=0)
    #: each albedo is held below this multiple of the start's median albedo (per channel) by a
    #: one-sided penalty on log albedo above it; null: unbounded.  Without it a pixel whose every
    #: observation is an outlier of the bounded Geman–McClure loss can trade a grazing normal for
    #: an albedo of 1e25 (a physical albedo is at most 1, a capture's median one ~0.1–0.5)
    albedo_bound: float | None = Field(20.0, gt=1)
    anneal_eta: list[float] | None = None
    #: graduated smoothness: λ_albedo of the generated stages, large to small (replaces
    #: lambda_albedo there; a specular prior, lambda_specular > 0, is annealed by the same factors)
    anneal_lambda: list[float] | None = None
    relative_eta: bool = True
    #: graduated non-convexity of the generated robust stage (without anneal_eta): "auto"
    #: anneals η from 8η and 3η when more than 1 % of the L2 warm start's residuals exceed 3η
    #: (observations the model lacks, e.g. cast shadows, which can leave the L2 fit in a basin
    #: a Geman–McClure fit at η alone does not leave); "on": always; "off": never
    gnc: Literal["auto", "on", "off"] = "auto"

    @field_validator("gnc", mode="before")
    @classmethod
    def _yaml_switch(cls, v):
        return yaml_switch(v)

    @field_validator("anneal_lambda")
    @classmethod
    def _graduated(cls, v):
        if v is None:
            return v
        if not v:
            raise ValueError("loss.anneal_lambda must list at least one value (or be null)")
        if any(not (math.isfinite(x) and x >= 0) for x in v):
            raise ValueError(f"loss.anneal_lambda values must be finite and >= 0, got {v}")
        if v[0] <= 0:
            raise ValueError(f"loss.anneal_lambda must start above 0 (it anneals a prior from large to small), got {v}")
        if any(b > a for a, b in zip(v, v[1:])):
            raise ValueError(
                f"loss.anneal_lambda must be non-increasing (large to small), got {v}; "
                f"sorted: {sorted(v, reverse=True)}"
            )
        return v

    @model_validator(mode="after")
    def _anneal_pairs(self):
        if self.anneal_lambda and self.anneal_eta and len(self.anneal_lambda) != len(self.anneal_eta):
            raise ValueError(
                f"loss.anneal_lambda ({len(self.anneal_lambda)} values) and loss.anneal_eta "
                f"({len(self.anneal_eta)} values) pair stage by stage: give both the same length"
            )
        return self


class DepthPriorConfig(StrictModel):
    """The partial-depth prior: sparse known depths (camera-frame z, the fit's units) pulling the
    fitted depth by Σ weight·w_i·(z_i − ẑ_i)².  Either ``path`` (an (H, W) ``.npy`` of the image
    files' size, NaN or 0 where unknown, with optional ``weights``) or ``fraction`` (samples of
    the ground-truth depth: synthetic data or data with a true depth map, for demos and tests)."""

    path: str | None = None
    #: an (H, W) ``.npy`` of per-pixel confidences >= 0 (default 1 at every known depth)
    weights: str | None = None
    #: overall weight of the prior residuals (per known pixel, against one pixel's data residuals)
    weight: float = Field(100.0, gt=0)
    fraction: float | None = Field(None, gt=0, le=1)
    #: standard deviation of Gaussian noise added to the sampled depths (fraction only)
    noise: float = Field(0.0, ge=0)
    seed: int = 0

    @model_validator(mode="after")
    def _one_source(self):
        if (self.path is None) == (self.fraction is None):
            raise ValueError(
                "depth_prior needs exactly one of path (a .npy depth map, NaN where unknown) "
                "and fraction (samples of the true depth)"
            )
        if self.weights is not None and self.path is None:
            raise ValueError("depth_prior.weights goes with depth_prior.path (sampled depths all weigh 1)")
        if self.path is not None and self.noise > 0:
            raise ValueError("depth_prior.noise applies to fraction sampling, not to a loaded depth_prior.path")
        return self


class RenderConfig(StrictModel):
    geometry: Literal["synthetic", "ground_truth"] = "synthetic"


class OutputConfig(StrictModel):
    """The output folder of ``sfs-jax fit`` (see [the output folder](#the-output-folder))."""

    #: the folder written (atomically: it appears complete or not at all); ``--out`` sets it
    dir: str = "runs/fit"
    #: replace an existing folder (never a file); ``--overwrite`` sets it
    overwrite: bool = False
    #: normals.png, albedo.png, depth.png, residuals.png (and angular_error.png with ground truth)
    png: bool = True
    #: mesh.ply, the depth map as a triangle mesh with albedo vertex colours
    ply: bool = True
    #: a 16-bit normals.png (8 bit quantises the normals to 0.17° mean angular error)
    normals_16bit: bool = False
    #: axes of mesh.ply: opengl (x right, y up, z towards the viewer, what viewers expect) or
    #: opencv (the camera frame: x right, y down, z forward); named in the PLY header
    mesh_frame: Literal["opengl", "opencv"] = "opengl"
