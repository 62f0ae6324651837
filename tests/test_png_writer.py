"""``geo6dpose.io.write_png``, the one PNG writer: the bytes of the writers it replaced, atomic,
and a one-line error for what PNG cannot hold.

The references are the replaced writers' OpenCV calls, verbatim: ``cv2.imencode`` of the BGR
image (own_object.write_png, synthetic._png, demo's overlay) and ``cv2.imwrite`` with zlib level 3
(lmo_rgb._png16, whose builds promise byte-identical re-runs).
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from geo6dpose.errors import DataError
from geo6dpose.io import write_png

RNG = np.random.default_rng(7)
RGB = RNG.integers(0, 256, (48, 64, 3), dtype=np.uint8)
DEPTH = np.clip(np.rint(RNG.uniform(300, 1500, (48, 64))), 0, 65535).astype(np.uint16)
DEPTH[:5] = 0  # holes, as a depth map has


def test_rgb_bytes_are_the_former_writers(tmp_path):
    ok, ref = cv2.imencode(".png", cv2.cvtColor(RGB, cv2.COLOR_RGB2BGR))
    assert ok
    assert write_png(tmp_path / "rgb.png", RGB) == tmp_path / "rgb.png"
    assert (tmp_path / "rgb.png").read_bytes() == ref.tobytes()
    back = cv2.imread(str(tmp_path / "rgb.png"), cv2.IMREAD_UNCHANGED)[:, :, ::-1]
    np.testing.assert_array_equal(back, RGB)  # stored as RGB, not BGR


def test_depth16_bytes_are_the_former_writers(tmp_path):
    ok, ref = cv2.imencode(".png", DEPTH)
    write_png(tmp_path / "d.png", DEPTH)
    assert (tmp_path / "d.png").read_bytes() == ref.tobytes()
    # lmo_rgb's fixed level 3 (OpenCV's default is another level: the bytes differ)
    assert cv2.imwrite(str(tmp_path / "ref3.png"), DEPTH, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    write_png(tmp_path / "d3.png", DEPTH, compression=3)
    assert (tmp_path / "d3.png").read_bytes() == (tmp_path / "ref3.png").read_bytes()
    assert (tmp_path / "d3.png").read_bytes() != ref.tobytes()
    back = cv2.imread(str(tmp_path / "d3.png"), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, DEPTH)


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.float64), np.zeros((4, 4), np.int32),
                                 np.zeros((4, 4, 4), np.uint8), np.zeros((0, 4), np.uint8)],
                         ids=["float64", "int32", "rgba", "empty"])
def test_unwritable_arrays_raise_and_leave_the_old_file(tmp_path, bad):
    """OpenCV would cast a float or int32 array to 8 bit without a word: refused instead."""
    path = tmp_path / "x.png"
    write_png(path, RGB)
    before = path.read_bytes()
    with pytest.raises(DataError, match="cannot write a .* as PNG") as e:
        write_png(path, bad)
    assert str(path) in str(e.value) and "\n" not in str(e.value)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.png"]  # no temp file left


def test_failed_encode_raises(tmp_path, monkeypatch):
    monkeypatch.setattr(cv2, "imencode", lambda *a, **k: (False, None))
    with pytest.raises(DataError, match="cannot encode the image as PNG"):
        write_png(tmp_path / "x.png", RGB)
    assert not (tmp_path / "x.png").exists()
