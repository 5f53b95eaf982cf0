"""Loaders for photometric-stereo data sets; each returns a validated :class:`sfs_jax.scene.Scene`."""

from .diligent import load_diligent
from .folder import load_folder
from .load import load_scene
from .mitsuba import load_mitsuba
from .uw_psm import load_uw_psm

__all__ = ["load_diligent", "load_folder", "load_mitsuba", "load_scene", "load_uw_psm"]
