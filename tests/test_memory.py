"""Memory known before it is spent: the estimates of :mod:`sfs_jax.memory` and the refusals."""

import numpy as np
import pytest

from sfs_jax import memory
from sfs_jax.errors import InputError
from sfs_jax.fitting import check_fit_memory
from sfs_jax.synthetic import make_scene


def test_estimates_grow_with_pixels_images_and_channels():
    base = memory.fit_peak_bytes(128 * 128, 8)
    assert memory.fit_peak_bytes(256 * 256, 8) > base
    assert memory.fit_peak_bytes(128 * 128, 16) > base
    assert memory.fit_peak_bytes(128 * 128, 8, channels=3) > base
    assert memory.synthetic_peak_bytes(4096, 4096, 512) > 200 * 2**30  # the 32 GiB allocation, and more


def test_refusal_is_one_line_with_the_figures():
    memory.check_fits_in_memory(1.0e9, "x", "y", available=2.0e9)  # fits
    with pytest.raises(InputError) as e:
        memory.check_fits_in_memory(3.0 * 2**30, "the fit", "downsample", available=2.0 * 2**30)
    msg = str(e.value)
    assert "3.0 GiB" in msg and "2.0 GiB available" in msg and "downsample" in msg and "\n" not in msg


def test_available_memory_is_positive():
    assert 0 < memory.available_bytes() < float("inf")


def test_a_fit_beyond_memory_names_a_downsample_that_fits(monkeypatch):
    scene = make_scene(scene="sphere", size=64, num_lights=8)
    need = check_fit_memory(scene)
    have = memory.fit_peak_bytes(64 * 64 / 4, 8) / 0.9 + 1.0  # a downsample of 2 just fits
    monkeypatch.setattr("sfs_jax.fitting.available_bytes", lambda: have)
    with pytest.raises(InputError, match=r"data.downsample: 2\)") as e:
        check_fit_memory(scene)
    assert need > 0.9 * have and "\n" not in str(e.value)
    monkeypatch.setattr("sfs_jax.fitting.available_bytes", lambda: memory.BASE_BYTES)  # nothing fits
    with pytest.raises(InputError, match="fit fewer images"):
        check_fit_memory(scene)


def test_the_estimate_is_said_before_the_fit():
    lines = []
    scene = make_scene(scene="sphere", size=16, num_lights=4)
    check_fit_memory(scene, lines.append)
    assert len(lines) == 1 and "estimated peak memory" in lines[0] and "4 images" in lines[0]
    assert np.isfinite(memory.fit_peak_bytes(1, 1))
