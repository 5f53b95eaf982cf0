"""Rig analysis: when is a point ("pinhole") light good enough?

A rig is a set of lights (spheres, discs or points: position, radius, intensity, axis, emission
falloff) and an object (its distance from the camera and its radius, which spans the working
volume).  The analysis compares every area light with its *naive point light* — the R = 0
member of its family (docs/model.md, Lights: point limit of an area light): a sphere light's
point light has the same centre, intensity and falloff; a disc light's is the point at its
centre with the emitter cosine as its falloff, f = max(-l·S, 0), which is the disc's far
field.  It answers in three ways:

* :func:`deviation_samples` / :func:`relative_deviation`: the irradiance deviation
  (E_area - E_point)/E_point over normals at angle ω from the light and positions in the
  working volume (R/d the light's radius over its distance).  Snyder's closed form says a
  sphere light *is* its point light while the whole sphere is above the horizon
  (ω ≤ π/2 - σ, σ = asin(R/d)): the deviation is exactly zero there and lives only in the band
  around the horizon; a disc deviates everywhere, by -(R/d)²/(1 + (R/d)²) on its axis
  (E = I0/(R² + d²) against I0/d²).
* :func:`point_fit_error`: the mean normal error of a point-model fit of a synthetic sphere of
  the object's size at the object's distance, rendered under the rig's area lights (Lambert,
  L2) — what the approximation costs a fit.
* :func:`effective_point_light`: the point light (position offset, intensity, attenuation
  constant a in att = a + r², emission exponent) that best mimics each area light over the
  working volume (optimistix least squares), and how much mismatch remains.

:func:`analyse_rig` runs all three; :func:`write_rig_outputs` writes ``rig_report.json``,
``deviation.png`` and ``effective_lights.json``; ``sfs-jax rig CONFIG`` is the command.

One module per concept: :mod:`.schema` (the rig file: :class:`RigConfig` and its models, no
JAX), :mod:`.photometry` (the rig's lights, deviation maps and summaries, the horizon and
on-axis formulas), :mod:`.experiment` (the synthetic sphere, its fits, :func:`analyse_rig`)
and :mod:`.report` (verdict, table, chart, files).  The point lights that stand for area
lights (naive and effective) are library material in :mod:`sfs_jax.model.lights.effective`.

The names below resolve on first use (PEP 562): the schema imports no JAX, and the command
line reads a rig file through it, so a bad rig file is reported in 0.7 s instead of the 6 s
that importing JAX and the fitter takes.
"""

import importlib as _importlib

#: the public names (``sfs_jax.rig.__all__`` before the split) and the module each lives in
_EXPORTS = {
    "RigConfig": ".schema",
    "load_rig": ".schema",
    "rig_from_dict": ".schema",
    "rig_lights": ".photometry",
    "naive_point_light": "sfs_jax.model.lights.effective",
    "working_volume": ".photometry",
    "normals_at_angle": "sfs_jax.model.lights.effective",
    "relative_deviation": ".photometry",
    "deviation_samples": ".photometry",
    "deviation_summary": ".photometry",
    "line_deviation_map": ".photometry",
    "horizon_omegas": ".photometry",
    "sphere_horizon_irradiance": ".photometry",
    "disc_axis_deviation": ".photometry",
    "object_camera": ".experiment",
    "render_rig_sphere": ".experiment",
    "stated_median_depth": ".experiment",
    "rig_fit_scene": ".experiment",
    "point_fit_error": ".experiment",
    "effective_point_light": "sfs_jax.model.lights.effective",
    "analyse_rig": ".experiment",
    "verdict": ".report",
    "format_table": ".report",
    "effective_light_entry": ".report",
    "plot_deviation": ".report",
    "write_rig_outputs": ".report",
}
_SUBMODULES = ("schema", "photometry", "experiment", "report")

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(_importlib.import_module(_EXPORTS[name], __name__), name)
    elif name in _SUBMODULES:
        value = _importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__) | set(_SUBMODULES))
