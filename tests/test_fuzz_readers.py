"""Random bytes and truncations into every reader: image files of each format, masks, ``.npy``
arrays, light files, intrinsics files, response tables and a whole folder capture.  A reader
either returns what it read or raises :class:`~sfs_jax.scene.DataError` (one line, naming the
file); any other exception is a bug.  Fixed seed, bounded examples (CI's share is seconds)."""

from __future__ import annotations

import io
import json

import imageio.v3 as iio
import numpy as np
import pytest
import tifffile
import yaml
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from sfs_jax.io._common import read_mask, read_npy
from sfs_jax.io.folder import load_folder, read_light_file
from sfs_jax.io.images import read_image, read_response_table
from sfs_jax.io.intrinsics import read_intrinsics
from sfs_jax.scene import DataError

SETTINGS = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def _valid_files() -> dict[str, bytes]:
    """A small valid file of each image format (written by other libraries than the readers)."""
    rng = np.random.default_rng(0)
    img16 = (rng.random((6, 5)) * 65535).astype(np.uint16)
    out = {}
    buf = io.BytesIO()
    iio.imwrite(buf, img16, extension=".png")
    out[".png"] = buf.getvalue()
    buf = io.BytesIO()
    tifffile.imwrite(buf, rng.random((6, 5)).astype(np.float32))
    out[".tif"] = buf.getvalue()
    rgbe = b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 2 +X 3\n" + bytes(rng.integers(1, 255, 2 * 3 * 4, dtype=np.uint8))
    out[".hdr"] = rgbe
    buf = io.BytesIO()
    np.save(buf, rng.random((6, 5)))
    out[".npy"] = buf.getvalue()
    return out


VALID = _valid_files()


def _one_line(e: DataError, name: str) -> None:
    msg = str(e)
    assert "\n" not in msg.strip() and name in msg, msg


def _read(path) -> None:
    """Every reader a file of this suffix reaches."""
    if path.suffix == ".npy":
        read_npy(path, "array")
    else:
        read_image(path)


@pytest.mark.parametrize("suffix", [".png", ".tif", ".hdr", ".exr", ".dng", ".jpg", ".npy"])
@SETTINGS
@seed(20261217)
@given(data=st.binary(min_size=0, max_size=400))
def test_random_bytes_into_each_reader(tmp_path, suffix, data):
    if suffix == ".exr":
        pytest.importorskip("OpenEXR")
    if suffix == ".dng":
        pytest.importorskip("rawpy")
    path = tmp_path / f"f{suffix}"
    path.write_bytes(data)
    try:
        _read(path)
    except DataError as e:
        _one_line(e, path.name)


@pytest.mark.parametrize("suffix", sorted(VALID))
@SETTINGS
@seed(20261217)
@given(cut=st.floats(0.0, 1.0), flip=st.integers(0, 10_000))
def test_truncated_or_flipped_files(tmp_path, suffix, cut, flip):
    data = bytearray(VALID[suffix])
    data = data[: int(len(data) * cut)]
    if data:
        data[flip % len(data)] ^= 0xFF
    path = tmp_path / f"f{suffix}"
    path.write_bytes(bytes(data))
    try:
        _read(path)
    except DataError as e:
        _one_line(e, path.name)


def test_the_valid_files_read():
    """The fuzzing starts from files that do read (so truncation is what breaks them)."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        for suffix, data in VALID.items():
            path = Path(d) / f"f{suffix}"
            path.write_bytes(data)
            _read(path)


TEXT_READERS = {
    "mask.png": lambda p: read_mask(p, (6, 5)),
    "lights.yaml": read_light_file,
    "lights.json": read_light_file,
    "K.txt": read_intrinsics,
    "calib.yaml": read_intrinsics,
    "calib.xml": read_intrinsics,
    "cameras.txt": read_intrinsics,
    "response.txt": read_response_table,
}

#: text that looks like each file but is not quite right
SKELETONS = {
    "lights.yaml": ["lights:\n  - direction: [0, 0, -1]\n", "lights: 3\n", "images: [a.png]\n"],
    "lights.json": [json.dumps({"lights": [{"direction": [0, 0, -1]}]})],
    "K.txt": ["800 0 31.5\n0 800 31.5\n0 0 1\n", "1 2 3\n"],
    "calib.yaml": [
        "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [1, 0, 0]\n"
    ],
    "calib.xml": ['<?xml version="1.0"?>\n<opencv_storage><camera_matrix type_id="opencv-matrix"><rows>3</rows>'],
    "cameras.txt": ["1 PINHOLE 640 480 800 800 320 240\n", "1 OPENCV 640 480\n", "2 WEIRD 1 1 1\n"],
    "response.txt": ["0\n0.5\n1\n", "1\n0\n"],
    "mask.png": [""],
}


@pytest.mark.parametrize("name", sorted(TEXT_READERS))
@SETTINGS
@seed(20261217)
@given(data=st.data())
def test_random_text_and_bytes_into_the_other_readers(tmp_path, name, data):
    base = data.draw(st.sampled_from(SKELETONS[name]))
    cut = data.draw(st.integers(0, max(len(base), 1)))
    noise = data.draw(st.one_of(st.text(max_size=40), st.binary(max_size=40).map(lambda b: b.decode("latin-1"))))
    path = tmp_path / name
    content = base[:cut] + noise
    path.write_bytes(
        content.encode("utf-8", "surrogatepass") if data.draw(st.booleans()) else content.encode("latin-1", "replace")
    )
    try:
        TEXT_READERS[name](path)
    except DataError as e:
        _one_line(e, path.name)


@SETTINGS
@seed(20261217)
@given(
    doc=st.recursive(
        st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=8),
        lambda c: (
            st.lists(c, max_size=3)
            | st.dictionaries(
                st.sampled_from(
                    ["lights", "images", "mask", "camera", "direction", "position", "intensity", "frame", "gamma"]
                ),
                c,
                max_size=4,
            )
        ),
        max_leaves=12,
    )
)
def test_random_light_files_into_a_folder_capture(tmp_path, doc):
    """A folder of good images with a random light file: loaded, or one DataError."""
    for k in range(3):
        iio.imwrite(tmp_path / f"img_{k}.png", (np.arange(30).reshape(6, 5) * (k + 1) * 300).astype(np.uint16))
    iio.imwrite(tmp_path / "mask.png", np.full((6, 5), 255, np.uint8))
    (tmp_path / "lights.yaml").write_text(yaml.safe_dump(doc))
    try:
        load_folder(tmp_path)
    except DataError as e:
        assert "\n" not in str(e).strip(), str(e)
