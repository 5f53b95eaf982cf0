"""No more model than the scene needs: ``model.light: auto`` and ``model.reflectance: auto``.

Families, simplest first (each member contains the one before it):
    lights       directional ⊂ point ⊂ spot (power falloff, axis and exponent free)
                 ⊂ sphere (radius free; with the spot falloff when that was kept)
    reflectance  lambert ⊂ + ambient (one offset b for every image) ⊂ blinn_phong with one
                 global specular strength and shininess ⊂ blinn_phong with a specular map
    albedo       uniform (one value per channel) ⊂ per pixel (``model.albedo: auto``);
                 of colour images, grey (one value for every channel) ⊂ RGB
                 (``model.albedo_colour: auto``: chosen at the start like the extent, and an
                 RGB albedo probed again at the chosen fit when grey was kept)

The choice climbs the ladder.  Every full fit uses all images; every ``model.held_out_every``-th
image (from image 1) is held out of the *probes* and scored on:

1. directional against point needs no fit when the lights' positions are known: a directional
   model is kept when, over the object at its starting depth, every light's direction varies
   by less than ``model.directional_tolerance_deg`` and its irradiance factor f(l)/att(r) by
   less than 2 % (:func:`directional_deviation`);
2. the simplest model is fitted (the configured stages: L2, then the robust loss); with
   ``model.albedo: auto`` its albedo is chosen first at the least-squares start (a uniform and
   a per-pixel albedo projected onto that shape and scored like a probe, but by squared
   residuals: where a poor start and a texture both leave large residuals a robust cost
   saturates for both and cannot tell them apart), so a textured object
   is not fitted with a uniform albedo first; a uniform albedo kept is probed per pixel again
   at the fitted shape (projection alone);
3. each richer rung is first *probed*: from the last kept fit, its new parameters alone are
   fitted on the training images with the shape held and the albedo eliminated in closed form
   (variable projection, :func:`projected_residuals`; a small dense LM).  The ambient offset's
   probe frees the shape's relief scale with it (:func:`with_relief`): a ring of lights sees an
   offset much as normals flattened towards the camera, so a Lambertian fit has absorbed it
   into a flatter shape, and with the shape held no offset would pay.  A rung is kept when that
   lowers the held-out error by more than ``model.min_improvement`` (relative, against the kept
   model measured the same way) without raising the BIC; then the rung is fitted in full
   (shape, albedo and its parameters together) as a plain fit of that model would be, from the
   configured start with its new parameters at their starting values, and kept when the full
   fit pays in turn against the kept fit (the same test on full fits).
   Otherwise the climb of that family stops;
4. lights first, then reflectance (the ambient offset, then the lobe, which is tried whether
   or not the offset paid: the two are independent additions); when the lobe is kept and the lights are still point
   lights, the light rungs are probed once more from the Blinn–Phong fit (highlights a
   Lambertian fit misfits can hide what the lights need);
5. the last kept fit is the result (when nothing richer pays, auto costs the plain fit plus
   the probes).

Held-out error: the mean of the data term's per-residual cost over the held-out images
(Geman–McClure ρ(x) = x²/(η² + x²) with the fit's η, or x² for L2) — the energy the fit
minimises, evaluated on images it did not see (a probe fits one radius or falloff exponent
shared by all lights, so the held-out images' lights have it too).
BIC = n ln(E/n) + p ln n on the training residuals (n residuals, p free parameters).

The full fits solve shape and light radius (or falloff) in one structured step
(:mod:`sfs_jax.solvers.structured`, its Schur block): alternating them had left a sphere-light
fit started at a small radius along the shallow (depth scale, radius) valley.
"""

from .climb import Climb, select_model
from .ladder import Ladder, Rung, ladder_table
from .probes import (
    count_parameters,
    directional_deviation,
    held_out_error,
    held_out_images,
    project_albedo,
    projected_residuals,
    richer_lights,
    with_relief,
)

__all__ = [
    "Climb",
    "Ladder",
    "Rung",
    "count_parameters",
    "directional_deviation",
    "held_out_error",
    "held_out_images",
    "ladder_table",
    "project_albedo",
    "projected_residuals",
    "richer_lights",
    "select_model",
    "with_relief",
]
