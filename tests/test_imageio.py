"""Image readers (linear output, channel order, EXIF time) and the EXR writer/reader."""

import datetime as dt
import json

import cv2
import numpy as np
import pytest
from PIL import Image

from pipeline.errors import InputError
from pipeline.imageio import linear_to_srgb, read_exr, read_image, srgb_to_linear, write_exr


def test_srgb_transfer_function():
    # IEC 61966-2-1 reference points: 0.5 -> ((0.5+0.055)/1.055)^2.4; 0.04045 is the junction
    assert srgb_to_linear(0.5) == pytest.approx(((0.555) / 1.055) ** 2.4, rel=1e-15)
    assert srgb_to_linear(0.04045) == pytest.approx(0.04045 / 12.92, rel=1e-12)
    # the standard's rounded constants make the branches meet only to ~1e-5 relative
    assert srgb_to_linear(0.04045 + 1e-12) == pytest.approx(0.04045 / 12.92, rel=2e-5)
    x = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12)


def test_png8_is_srgb_decoded_rgb_order(tmp_path):
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 10, 128, 250
    cv2.imwrite(str(tmp_path / "a.png"), rgb[..., ::-1])
    img, meta = read_image(tmp_path / "a.png")
    assert img.dtype == np.float32 and img.shape == (4, 5, 3)
    np.testing.assert_allclose(img[0, 0], srgb_to_linear(np.array([10, 128, 250]) / 255.0), rtol=1e-6)
    assert meta["encoding"] == "srgb" and meta["bit_depth"] == 8 and meta["saturation"] == 1.0


@pytest.mark.parametrize("suffix", [".png", ".tif"])
def test_16bit_is_linear(tmp_path, suffix):
    rgb = np.zeros((3, 3, 3), np.uint16)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 1000, 30000, 65535
    cv2.imwrite(str(tmp_path / f"a{suffix}"), rgb[..., ::-1])
    img, meta = read_image(tmp_path / f"a{suffix}")
    np.testing.assert_allclose(img[1, 1], np.array([1000, 30000, 65535]) / 65535.0, rtol=1e-6)
    assert meta["encoding"] == "linear" and meta["bit_depth"] == 16


def test_jpeg_with_exif_capture_time(tmp_path):
    a = np.full((16, 16, 3), (40, 160, 90), np.uint8)
    im = Image.fromarray(a)
    ex = Image.Exif()
    ex[0x0110] = "TestCam"
    ex.get_ifd(0x8769)[0x9003] = "2024:05:06 07:08:09"
    ex.get_ifd(0x8769)[0x9011] = "+02:00"
    im.save(tmp_path / "a.jpg", exif=ex.tobytes(), quality=95)
    img, meta = read_image(tmp_path / "a.jpg")
    assert meta["capture_time"] == dt.datetime(2024, 5, 6, 7, 8, 9, tzinfo=dt.timezone(dt.timedelta(hours=2)))
    assert meta["camera_model"] == "TestCam"
    # a flat colour survives JPEG within a couple of codes
    np.testing.assert_allclose(linear_to_srgb(img[8, 8]) * 255, [40, 160, 90], atol=3)
    Image.fromarray(a).save(tmp_path / "b.jpg")
    assert read_image(tmp_path / "b.jpg")[1]["capture_time"] is None


def test_exr_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    ch = {c: rng.random((7, 9)).astype(np.float32) for c in ("R", "G", "B", "distance")}
    truth = {"beam": [[0.0, 0.1, 0.2]], "pixels": [[1.5, 2.5]]}
    write_exr(tmp_path / "r.exr", ch, {"rrte_truth": json.dumps(truth), "rrte_config": "{}"})
    back, attrs = read_exr(tmp_path / "r.exr")
    for k, v in ch.items():
        np.testing.assert_array_equal(back[k], v)  # float32 stored losslessly (ZIP)
    assert json.loads(attrs["rrte_truth"]) == truth
    img, meta = read_image(tmp_path / "r.exr")
    np.testing.assert_array_equal(img[..., 1], ch["G"])
    assert meta["encoding"] == "linear" and meta["exr_header"]["rrte_config"] == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.exr"]


def test_exr_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="must be a string"):
        write_exr(tmp_path / "x.exr", {"R": np.zeros((2, 2))}, {"a": 1})
    with pytest.raises(InputError, match="one shape"):
        write_exr(tmp_path / "x.exr", {"R": np.zeros((2, 2)), "G": np.zeros((3, 2))})
    with pytest.raises(InputError, match="does not exist"):
        write_exr(tmp_path / "no" / "x.exr", {"R": np.zeros((2, 2))})
    assert list(tmp_path.iterdir()) == []


def test_corrupt_and_unsupported_files(tmp_path):
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(tmp_path / "ok.jpg")
    (tmp_path / "trunc.jpg").write_bytes((tmp_path / "ok.jpg").read_bytes()[:300])
    (tmp_path / "junk.png").write_bytes(b"not a png" * 20)
    (tmp_path / "junk.exr").write_bytes(b"not an exr" * 20)
    (tmp_path / "a.bmpx").write_bytes(b"x")
    for name, msg in [("trunc.jpg", "cannot decode JPEG"), ("junk.png", "cannot decode"),
                      ("junk.exr", "cannot read OpenEXR"), ("a.bmpx", "unsupported image type"),
                      ("missing.png", "not found")]:
        with pytest.raises(InputError, match=msg) as ei:
            read_image(tmp_path / name)
        assert str(ei.value).startswith(str(tmp_path / name))


def test_raw_needs_rawpy(tmp_path):
    try:
        import rawpy  # noqa: F401
    except ImportError:
        (tmp_path / "a.dng").write_bytes(b"II*\x00" + b"\x00" * 100)
        with pytest.raises(InputError, match=r"rrte\[raw\]"):
            read_image(tmp_path / "a.dng")
    else:
        (tmp_path / "a.dng").write_bytes(b"not raw" * 10)
        with pytest.raises(InputError, match="camera RAW"):
            read_image(tmp_path / "a.dng")
