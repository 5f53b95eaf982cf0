"""What every light shares: the :class:`Light` base, attenuation att(r) = a + b·r + c·r²,
the direction to a light, stacking a rig, and the checks and clamps the models use."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ...errors import InputError
from .._math import divisor_floor, safe_norm, safe_normalize


def as_float(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def concrete(x):
    """``x`` as a NumPy array, or None while it is traced (then checks wait for concrete values)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def require(ok, message: str):
    """Raise ``ValueError(message)`` unless ``ok`` holds (skipped for traced values)."""
    ok = concrete(ok)
    if ok is not None and not bool(np.all(ok)):
        raise InputError(message)


# --------------------------------------------------------------------------- helpers


def attenuation(r, coeffs):
    """att(r) = a + b·r + c·r² with ``coeffs = (a, b, c)``; (0, 0, 1) is the physical r².

    Floored at a tiny positive number, so a point exactly at the light gives a large finite
    factor (multiplied there by n·l = 0) rather than 0/0.  The floor is 1e-12 in float64 and
    1e-15 in float32 (not float32's zero length 1e-20): the derivative of I0/att in att is
    -I0/att², which must stay finite at the floor (1e30·I0 in float32; 1e40 overflowed, and
    0·∞ made the gradient NaN at the light).  It is applied with ``where``, not ``maximum``,
    so the floored branch passes no gradient (``maximum``'s derivative multiplies by 0)."""
    a, b, c = coeffs[..., 0], coeffs[..., 1], coeffs[..., 2]
    att = a + b * r + c * r * r
    floor = divisor_floor(r)
    return jnp.where(att > floor, att, floor)


def check_attenuation(coeffs):
    require(coeffs.shape[-1:] == (3,), f"attenuation must be (a, b, c), got shape {coeffs.shape}")
    require(coeffs >= 0, f"attenuation coefficients (a, b, c) must be >= 0, got {concrete(coeffs)}")
    require(jnp.sum(coeffs, -1) > 0, "attenuation (a, b, c) must not be all zero; use (0, 0, 1) for r²")


def to_light(position, points):
    """Unit direction l = (P - X)/r and distance r from points X to a light at P."""
    d = position - points
    r = safe_norm(d)
    return safe_normalize(d), r


def stack(lights: list) -> "Light":
    """Stack K lights of one class into one module with a leading axis K."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *lights)


def num_lights(lights: "Light") -> int:
    leaves = jax.tree.leaves(lights)
    return int(leaves[0].shape[0]) if leaves and leaves[0].ndim > 0 else 1


def clamp(x, lo, hi):
    """clip(x, lo, hi) whose derivative is 1 (not clip's ½) exactly at the bounds."""
    return jnp.where(x > hi, hi, jnp.where(x < lo, lo, x))


def clip_cos(x):
    return clamp(x, -1.0, 1.0)


class Light(eqx.Module):
    """Base class: a light source in the camera frame."""

    def irradiance(self, points, normals):  # pragma: no cover - abstract
        raise NotImplementedError

    def specular_source(self, points):  # pragma: no cover - abstract
        raise NotImplementedError
