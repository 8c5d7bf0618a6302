"""An images job's mask: read in full under the caps, a JPEG's scans counted before it is decoded."""

from __future__ import annotations

import io

import pytest
from PIL import Image

from engine.errors import MeshError
from engine.io.mask import MAX_JPEG_SCANS, check_mask, jpeg_scans
from engine.meshdata import MeshLimits
from service.testing.hostile_corpus import scan_bomb


def test_a_jpegs_scans_are_counted_on_its_bytes():
    plain, progressive = io.BytesIO(), io.BytesIO()
    Image.new("RGB", (32, 32)).save(plain, format="JPEG")
    Image.new("RGB", (32, 32)).save(progressive, format="JPEG", progressive=True)
    assert jpeg_scans(plain.getvalue()) == 1 and jpeg_scans(progressive.getvalue()) == 10
    assert jpeg_scans(scan_bomb(200)) == 209


def test_a_mask_is_read_in_full_or_refused_with_its_code(tmp_path):
    ok = tmp_path / "ok.png"
    Image.new("L", (64, 64), 255).save(ok)
    check_mask(ok, limits=MeshLimits())
    bomb = tmp_path / "bomb.jpg"
    bomb.write_bytes(scan_bomb(MAX_JPEG_SCANS))
    with pytest.raises(MeshError) as info:
        check_mask(bomb, limits=MeshLimits())
    assert info.value.code == "image_too_large" and "scans" in str(info.value)
    big = tmp_path / "big.png"
    Image.new("L", (100, 100)).save(big)
    with pytest.raises(MeshError) as info:
        check_mask(big, limits=MeshLimits(max_image_pixels=9999))
    assert info.value.code == "image_too_large"
    for name, data in (("tiny.png", None), ("junk.png", b"not an image")):
        path = tmp_path / name
        if data is None:
            Image.new("L", (4, 4)).save(path)
        else:
            path.write_bytes(data)
        with pytest.raises(MeshError) as info:
            check_mask(path, limits=MeshLimits())
        assert info.value.code == "unsupported_media_type"
