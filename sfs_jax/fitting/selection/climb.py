"""The climb: :func:`select_model` starts from the simplest model and tries each richer rung in
turn (probe, then full fit when the probe pays), lights first, then reflectance, then the albedo's
extent.  Each step is a function of the climb's state (:class:`Climb`)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ...config import Config
from ...model import lights as L
from ...scene import Scene
from ..driver import choose_global_light, refit_without_global_light
from ..light_model import light_model_name, model_lights
from ..problem import as_dtype
from ..pyramid import crop_to_mask
from ..start import initial_params
from .ladder import Ladder, Rung, config_for, fmt, model_name, rung_globals, rung_line, rung_stages
from .probes import (
    DEPTH_SCALE,
    PROBE_VARIABLES,
    RELIEF,
    directional_deviation,
    richer_lights,
    specular_material,
    surface_centre,
    with_albedo,
)

__all__ = ["Climb", "select_model"]


@dataclasses.dataclass
class Climb:
    """What every climb step reads: the ladder, the cropped scene, the config (at the start's
    working distance), the fit's dtype, the data's lights and the probes made so far."""

    lad: Ladder
    scene: Scene
    cfg: Config
    dtype: object
    data_lights: object
    say: Callable
    #: a probe made from the kept fit, reused while that fit is still the kept one
    probes: dict = dataclasses.field(default_factory=dict)

    def stages_for(self, model: dict) -> list:
        return rung_stages(self.cfg, model.get("specular") == "per_pixel", rung_globals(model))


def consider(c: Climb, cand: dict, probed, rung, ref, lights) -> bool:
    """Keep ``cand`` when its probe pays: fit it in full as a plain fit of that model would,
    from the configured start (``initial_params``, e.g. the Blinn–Phong start that estimates
    the lobe) with ``lights`` at their nesting values.  Neither the last fit's shape nor the
    probed values are a good start: the depth scale is the least observed direction of a
    near-light fit and a model that misfits drifts along it (a point model of area-lit data
    moves the object towards the lights); values probed on that shape carry the drift, and the
    (depth scale, radius) valley keeps a fit started there."""
    lad = c.lad
    ok = rung.held_out_error is None or np.isfinite(rung.held_out_error)
    if ok and lad.pays(rung, ref):
        lad.rungs.append(rung)
        restart = as_dtype(initial_params(c.scene, config_for(c.cfg, cand), lights)[0], c.dtype)
        params, full = lad.fit(cand, restart, c.stages_for(cand), note="kept: fitted in full from the start")
        if full.held_out_error is not None and not np.isfinite(full.held_out_error):
            full.note = "refit diverged: dropped"
            lad.rungs.append(full)
            c.say(rung_line(rung) + "\n" + rung_line(full))
            return False
        if not lad.pays(full):
            # the probe's gain did not survive the full fit (measured like the kept fit)
            full.note = "fitted in full: does not pay against the kept fit"
            lad.rungs.append(full)
            c.say(rung_line(rung) + "\n" + rung_line(full))
            return False
        lad.keep(cand, params, full)
        c.say(rung_line(rung) + "\n" + rung_line(full))
        return True
    rung.note += (
        (
            f"; does not pay (kept model measured so: held-out {fmt(ref[0])}, BIC {fmt(ref[1])})"
            if ref is not None
            else "; does not pay"
        )
        if ok
        else "; diverged"
    )
    lad.rungs.append(rung)
    c.say(rung_line(rung))
    return False


def probe_light(c: Climb, step: str, note: str = "") -> tuple:
    """The probe of light rung ``step`` (spot, sphere) from the kept fit: its shared value free."""
    lad = c.lad
    key = (lad.kept_count, step, lad.model["light"] == "spot" or lad.model.get("spot", False))
    if key not in c.probes:
        centre = surface_centre(c.scene.camera, lad.params.depth, c.scene.mask)
        cand = dict(lad.model, light=step, spot=key[2])
        lts = richer_lights(lad.params.lights, step, centre, c.cfg.model.light_radius_init)
        tmpl = eqx.tree_at(lambda p: p.lights, lad.params, lts)
        ref = lad.reference()
        probed, rung = lad.probe(cand, tmpl, PROBE_VARIABLES[step], note="probe: shape held, albedo projected" + note)
        c.probes[key] = (cand, probed, rung, ref, lts)
    return c.probes[key]


def probe_ambient(c: Climb) -> tuple:
    """The ambient offset's probe from the kept fit.  A Lambertian fit absorbs an offset into its
    shape (a ring of lights sees b much as normals flattened towards the camera), so with the
    shape held no offset pays: the probe frees the offset and the relief scale together."""
    lad = c.lad
    key = (lad.kept_count, "ambient")
    if key not in c.probes:
        cand = dict(lad.model, ambient=True)
        ref = lad.reference()
        probed, rung = lad.probe(
            cand, lad.params, ("ambient", RELIEF), note="probe: offset and relief scale free, albedo projected"
        )
        c.probes[key] = (cand, probed, rung, ref, lad.params.lights)
    return c.probes[key]


def climb_lights(c: Climb, note: str = "") -> None:
    """Point → spot → sphere, each considered from its probe."""
    for step in ("spot", "sphere"):
        consider(c, *probe_light(c, step, note))


def climb_area(c: Climb, note: str = "") -> None:
    """The declared discs or polygons against their point limit: nothing else to fit (the rig
    gives their size), the shape held but for its distance from the camera (a point model of
    area-lit data moves the object towards the lights), the albedo projected."""
    lad = c.lad
    cand = dict(lad.model, light=light_model_name(c.data_lights))
    ref = lad.reference()
    _, rung = lad.probe(
        cand,
        eqx.tree_at(lambda p: p.lights, lad.params, c.data_lights),
        (DEPTH_SCALE,),
        note="probe: the declared area lights, the shape's distance free, albedo projected" + note,
    )
    consider(c, cand, None, rung, ref, c.data_lights)


def climb_ambient(c: Climb) -> None:
    consider(c, *probe_ambient(c))


def consider_albedo(c: Climb, cand: dict, cand_params, note: str) -> None:
    """A richer albedo probed at the kept shape by projection alone (L2 scores, as at the start)."""
    lad = c.lad
    base = lad.projected(lad.model, lad.params, l2=True)
    rung = lad.projected(cand, cand_params, l2=True, note=note)
    consider(c, cand, None, rung, (base.held_out_error, base.bic), lad.params.lights)


def probe_gain(c: Climb, probe: tuple) -> float:
    """A probe's held-out error relative to the kept model measured as the probe was."""
    _, _, rung, ref, _ = probe
    base = ref[0] if ref is not None else c.lad.last_kept().held_out_error
    if rung.held_out_error is None or base is None:
        return 1.0
    return rung.held_out_error / base


def climb_lobe(c: Climb) -> bool:
    """Blinn–Phong with one global lobe, then (when that pays) a specular map fitted with the
    shape.  Returns whether the lobe was kept."""
    lad = c.lad
    cand = dict(lad.model, reflectance="blinn_phong", specular="global")
    tmpl = eqx.tree_at(
        lambda p: p.material, lad.params, specular_material(lad.params.material, c.cfg, False, c.scene.shape)
    )
    ref = lad.reference()
    probed, rung = lad.probe(cand, tmpl, PROBE_VARIABLES["blinn_phong"], note="probe: shape held, albedo projected")
    if not consider(c, cand, probed, rung, ref, lad.params.lights):
        return False
    cand = dict(lad.model, specular="per_pixel")
    tmpl = eqx.tree_at(
        lambda p: p.material, lad.params, specular_material(lad.params.material, c.cfg, True, c.scene.shape)
    )
    params, rung = lad.fit(cand, tmpl, c.stages_for(cand), note="specular map fitted with the shape")
    if lad.pays(rung) and np.isfinite(rung.held_out_error or 0.0):
        lad.keep(cand, params, rung)
    else:
        rung.note += "; does not pay"
        lad.rungs.append(rung)
    c.say(rung_line(rung))
    return True


def recheck_uniform_albedo(c: Climb) -> None:
    """The start can favour a per-pixel albedo that only absorbed the start's shape error (an
    unmodelled offset, near lights): at the final shape the uniform albedo is probed again and,
    when the per-pixel one does not pay against it, fitted in full and kept unless the
    per-pixel fit then pays against that."""
    lad = c.lad
    cand = dict(lad.model, albedo="uniform")
    uni = lad.projected(
        cand, lad.params, l2=True, note="probe at the chosen fit: albedo projected, uniform (L2 scores)"
    )
    per = lad.projected(lad.model, lad.params, l2=True)
    if lad.pays(per, (uni.held_out_error, uni.bic)):
        uni.note += "; the per-pixel albedo pays against it"
        lad.rungs.append(uni)
        c.say(rung_line(uni))
        return
    lad.rungs.append(uni)
    kept = lad.last_kept()
    restart = as_dtype(initial_params(c.scene, config_for(c.cfg, cand), lad.params.lights)[0], c.dtype)
    params, full = lad.fit(cand, restart, c.stages_for(cand), note="fitted in full from the start")
    ok = full.held_out_error is None or np.isfinite(full.held_out_error)
    if ok and not lad.pays(kept, (full.held_out_error, full.bic)):
        lad.keep(cand, params, full)
    else:
        full.note += "; the per-pixel fit pays against it" if ok else "; diverged"
        lad.rungs.append(full)  # the per-pixel fit stays the result (lad.kept_result)
    c.say(rung_line(uni) + "\n" + rung_line(full))


def with_interreflection(lad: Ladder, mode: str, say: Callable):
    """The chosen model's fit with ``model.interreflection`` ``mode`` (one_bounce: refitted
    without its global light; auto: that where it pays,
    :func:`~sfs_jax.fitting.driver.choose_global_light`), recorded as the ladder's last rung."""
    t0 = time.perf_counter()
    kept = lad.kept_result
    m = lad.kept_cfg.model.model_copy(update={"interreflection": mode})
    cfg = lad.kept_cfg.model_copy(update={"model": m})
    if mode == "one_bounce":
        result = refit_without_global_light(lad.whole, cfg, kept, lad.log, False)
    else:
        result = choose_global_light(lad.whole, cfg, kept, lad.log, False)
    info = result.init["interreflection"]
    chosen = info.get("chosen", "one_bounce")
    note = info.get("note", "model.interreflection: one_bounce (stated)")
    lad.rungs.append(
        Rung(
            f"interreflection {chosen}",
            dict(lad.model, interreflection=chosen),
            lad.last_kept().parameters,
            None,
            None,
            None,
            time.perf_counter() - t0,
            chosen != "none",
            note,
        )
    )
    say(f"model auto: interreflection {chosen} ({note})")
    result.model["interreflection"] = chosen
    return result


def select_model(scene: Scene, cfg: Config, log: Callable | None = print):
    """Climb the model ladder on ``scene`` (see the module docstring) and fit the chosen model
    on all images; returns the :class:`~sfs_jax.fitting.driver.FitResult` with ``model['ladder']``."""

    t_start = time.perf_counter()
    # the ladder climbs on the direct light; model.interreflection is applied to the chosen model
    interreflection = cfg.model.interreflection
    cfg = cfg.model_copy(update={"model": cfg.model.model_copy(update={"interreflection": "none"})})
    sc, box = crop_to_mask(scene)
    dtype = jnp.float64 if cfg.fit.dtype == "float64" else jnp.float32
    lad = Ladder(scene, sc, box, cfg, log)
    say = log or (lambda *_: None)
    light_auto, refl_auto = cfg.model.light == "auto", cfg.model.reflectance == "auto"
    data_lights = as_dtype(sc.lights, dtype)
    point_like = isinstance(data_lights, (L.PointLight, L.SphereLight))
    # a rig that declares flat area lights: their point limit first, the declared lights the rung
    area_declared = light_auto and isinstance(data_lights, (L.DiscLight, L.PolygonLight))

    # the start: lights from the data (or the configured model), Lambert when reflectance is auto
    if light_auto:
        lights = (
            richer_lights(data_lights, "point", None)
            if point_like
            else L.area_point_limit(data_lights)
            if area_declared
            else data_lights
        )
    else:
        lights = as_dtype(model_lights(sc.lights, cfg.model.light, cfg.model.light_radius_init), dtype)
    refl0 = "lambert" if refl_auto else cfg.model.reflectance
    albedo_auto = cfg.model.albedo == "auto"
    # the ladder's spot rung frees a PowerFalloff's axis and exponent (RUNG_VARIABLES): lights
    # with a given beam profile (BeamFalloff, which has neither) climb it as point lights do
    beam = isinstance(getattr(lights, "falloff", None), L.BeamFalloff)
    model = {
        "light": "point" if area_declared or beam else light_model_name(lights),
        "reflectance": refl0,
        "specular": cfg.model.specular if refl0 != "lambert" else None,
        "albedo": "per_pixel" if albedo_auto else cfg.model.albedo,
        "ambient": False,
    }
    colour = sc.images.ndim == 4
    colour_auto = colour and cfg.model.albedo_colour == "auto"
    if colour:
        model["albedo_colour"] = "rgb" if colour_auto else cfg.model.albedo_colour
    cfg0 = config_for(cfg, model)
    template, start = initial_params(sc, cfg0, lights, log)
    wd = start["working_distance"]
    # every later start at that distance
    cfg = cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"init_depth": wd["value"]})})
    cfg0 = config_for(cfg, model)
    template = as_dtype(template, dtype)

    if light_auto and (point_like or area_declared):
        dev = directional_deviation(lights, sc.camera, template.depth, sc.mask)
        directional = dev["max_angle_deg"] < cfg.model.directional_tolerance_deg and dev["max_irradiance_spread"] < 0.02
        note = (
            f"over the object each light's direction varies by up to {dev['max_angle_deg']:.2f} deg and its "
            f"irradiance factor by {100 * dev['max_irradiance_spread']:.1f} %: "
            + ("a directional model suffices" if directional else "a point model is needed")
        )
        say(f"model auto: {note}")
        lad.rungs.append(
            Rung("directional (analysis)", {"light": "directional"}, 0, None, None, None, 0.0, directional, note)
        )
        if directional:
            centre = surface_centre(sc.camera, template.depth, sc.mask)
            lights = richer_lights(lights, "directional", centre)
            template = eqx.tree_at(lambda p: p.lights, template, lights)
            model["light"] = "directional"

    if colour_auto:
        # grey ⊂ RGB, judged like the albedo's extent below, and first: one albedo for every
        # channel (a grey object under white lights) against one per channel
        grey_t = with_albedo(template, jnp.mean(template.material.albedo, -1))
        if not lad.start_choice(
            dict(model, albedo_colour="grey"),
            grey_t,
            dict(model, albedo_colour="rgb"),
            template,
            "one albedo for every channel, projected",
            "an albedo per channel, projected",
        ):
            model["albedo_colour"], template = "grey", grey_t

    if albedo_auto:
        # uniform ⊂ per pixel, judged before any fit at the least-squares start (both albedos
        # projected there): a textured object skips the uniform fit it would not keep
        per_pays = lad.start_choice(
            dict(model, albedo="uniform"),
            template,
            dict(model, albedo="per_pixel"),
            template,
            "albedo projected, uniform",
            "albedo projected per pixel",
        )
        model["albedo"] = "per_pixel" if per_pays else "uniform"

    c = Climb(lad, sc, cfg, dtype, data_lights, say)
    params, rung = lad.fit(model, template, c.stages_for(model), note="the simplest model: fitted in full")
    lad.keep(model, params, rung)
    say(rung_line(rung))

    if albedo_auto and lad.model["albedo"] == "uniform":
        # the uniform albedo fitted: the per-pixel one probed at its shape
        consider_albedo(
            c,
            dict(lad.model, albedo="per_pixel"),
            lad.params,
            "probe: shape held, albedo projected per pixel (L2 scores)",
        )

    # an ambient offset and an area light's wrap past the terminator both brighten the dim
    # side: whichever probe explains more of the held-out images is climbed first, and the other
    # is probed again from it
    climb_point = light_auto and model["light"] == "point" and not area_declared
    ambient_first = (
        refl_auto and climb_point and probe_gain(c, probe_ambient(c)) < probe_gain(c, probe_light(c, "sphere"))
    )
    if ambient_first:
        climb_ambient(c)
    if climb_point:
        climb_lights(c)
    climb_area_lights = area_declared and lad.model["light"] == "point"
    if climb_area_lights:
        climb_area(c)
    lights_climbed = lad.model["light"]

    if refl_auto:
        # the lobe is tried whether or not the offset paid: the two are independent additions
        if not ambient_first:
            climb_ambient(c)
        climb_lobe(c)
        # highlights the Lambertian rungs misfit can hide what the lights need: with the lobe
        # kept and the lights still point lights, their rungs are probed once more
        if lad.model["reflectance"] != "lambert" and light_auto and lights_climbed == "point":
            (climb_area if climb_area_lights else climb_lights)(c, note=" (again, with the lobe)")

    if albedo_auto and lad.model["albedo"] == "per_pixel":
        recheck_uniform_albedo(c)

    if colour_auto and lad.model.get("albedo_colour") == "grey":
        # the grey albedo kept: one per channel probed at the chosen shape
        rgb_t = with_albedo(lad.params, jnp.repeat(lad.params.material.albedo[..., None], sc.images.shape[-1], -1))
        consider_albedo(
            c,
            dict(lad.model, albedo_colour="rgb"),
            rgb_t,
            "probe at the chosen fit: an albedo per channel, projected (L2 scores)",
        )

    # every full fit was on all images: the last kept one is the result
    chosen = lad.model
    say(f"model auto: chose {model_name(chosen)}")
    result = lad.kept_result
    if interreflection != "none":
        result = with_interreflection(lad, interreflection, say)
    t_sel = time.perf_counter() - t_start
    result.model.setdefault("ambient", False)  # the fitted offset when the chosen model has one
    # the ladder's name: a declared disc's point limit is a point light (with the emitter's cosine)
    result.model["light"] = chosen["light"]
    result.model.update(
        {
            "selected": True,
            "ladder": [dataclasses.asdict(r) for r in lad.rungs],
            "held_out_images": [int(i) for i in np.nonzero(lad.held)[0]],
            "selection_s": t_sel,
        }
    )
    result.init["working_distance"] = wd
    result.timing["selection_s"] = t_sel
    result.timing["total_s"] = time.perf_counter() - t_start
    return result
