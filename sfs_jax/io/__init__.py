"""Loaders for photometric-stereo data sets; each returns a validated :class:`sfs_jax.scene.Scene`."""

from .mitsuba import load_mitsuba

__all__ = ["load_mitsuba"]
