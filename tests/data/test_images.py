from pathlib import Path

import numpy as np
import pytest
import torch

from bev360.data.images import raw_to_upright, upright_to_raw
from helpers.ci import require_module


def _raw(h=4, c=3):
    return np.arange(h * 2 * h * c, dtype=np.int64).reshape(h, 2 * h, c)


def test_left_square_turns_clockwise_right_counter_clockwise():
    raw = np.zeros((4, 8), dtype=np.uint8)
    raw[0, 0] = 1  # top-left of the left square → top-right after a clockwise turn
    raw[0, 4] = 2  # top-left of the right square → bottom-left after a counter-clockwise turn
    up = raw_to_upright(raw)
    assert up[0, 3] == 1 and up.sum() == 3
    assert up[3, 4] == 2


def test_matches_opencv_rotations():
    cv2 = require_module("cv2", "pip install opencv-python-headless (a bev360 dependency)")
    raw = np.random.default_rng(0).integers(0, 255, size=(6, 12, 3), dtype=np.uint8)
    expected = np.concatenate(
        (
            cv2.rotate(raw[:, :6], cv2.ROTATE_90_CLOCKWISE),
            cv2.rotate(raw[:, 6:], cv2.ROTATE_90_COUNTERCLOCKWISE),
        ),
        axis=1,
    )
    np.testing.assert_array_equal(raw_to_upright(raw), expected)


def test_numpy_round_trip_is_exact():
    raw = _raw(5)
    up = raw_to_upright(raw)
    assert up.shape == raw.shape and up.flags["C_CONTIGUOUS"]
    assert not np.array_equal(up, raw)
    np.testing.assert_array_equal(upright_to_raw(up), raw)
    np.testing.assert_array_equal(raw_to_upright(upright_to_raw(raw)), raw)


def test_torch_chw_and_bchw_agree_with_numpy():
    raw = _raw(4)
    chw = torch.from_numpy(raw).permute(2, 0, 1)
    up = raw_to_upright(chw)
    np.testing.assert_array_equal(up.permute(1, 2, 0).numpy(), raw_to_upright(raw))
    batch = torch.stack((chw, chw + 1))
    up_b = raw_to_upright(batch)
    assert up_b.shape == batch.shape
    torch.testing.assert_close(up_b[1], raw_to_upright(chw + 1))
    torch.testing.assert_close(upright_to_raw(up_b), batch)


def test_rejects_non_2_to_1_frames():
    with pytest.raises(ValueError, match="twice as wide"):
        raw_to_upright(np.zeros((4, 9, 3)))
    with pytest.raises(ValueError, match="twice as wide"):
        raw_to_upright(torch.zeros(3, 4, 4))
    with pytest.raises(TypeError, match="expected a numpy array or torch tensor, got list"):
        raw_to_upright([[0, 0]])


# ---------------------------------------------------------------------------------------------- pixel limits
def _count_decodes(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Make every ``cv2.imdecode`` call append the size of its buffer to the returned list (and still decode)."""
    import cv2

    calls: list[int] = []
    decode = cv2.imdecode

    def counted(buf, flags):
        calls.append(len(buf))
        return decode(buf, flags)

    monkeypatch.setattr(cv2, "imdecode", counted)
    return calls


@pytest.mark.parametrize("ext", [".png", ".jpg", ".webp", ".bmp", ".tiff", ".ppm", ".hdr"])
def test_the_header_gives_the_frame_size_without_decoding(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, ext: str
) -> None:
    import cv2

    from bev360.data.layout import image_header_size

    path = tmp_path / f"frame{ext}"
    assert cv2.imwrite(str(path), np.zeros((24, 48, 3), np.uint8))
    calls = _count_decodes(monkeypatch)
    assert image_header_size(path) == (48, 24)
    assert not calls
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    assert image_header_size(tmp_path / "junk.png") is None


def test_a_stored_frame_declaring_too_many_pixels_is_refused_before_decoding(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from bev360.data import layout
    from bev360.errors import UserError
    from helpers.images import declared_png

    path = declared_png(tmp_path / "0000000000.png", 20000, 10000)  # 2:1, as a real frame
    assert path.stat().st_size < 1024
    calls = _count_decodes(monkeypatch)
    with pytest.raises(
        layout.DatasetFormatError, match=r"0000000000\.png.*20000 × 10000.*MAX_IMAGE_PIXELS"
    ) as err:
        layout.read_image(path)
    assert isinstance(err.value, UserError) and "\n" not in str(err.value)
    assert not calls


def test_a_predict_frame_over_max_pixels_is_refused_naming_the_file_its_size_and_the_option(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from bev360.data.frames import MAX_FRAME_PIXELS, FrameTooLargeError, check_frame_pixels
    from bev360.errors import UserError
    from helpers.images import declared_png

    big = declared_png(tmp_path / "pano.png", 20000, 10000)
    calls = _count_decodes(monkeypatch)
    with pytest.raises(FrameTooLargeError, match=rf"pano\.png.*20000 × 10000.*max_pixels={MAX_FRAME_PIXELS}"):
        check_frame_pixels(big)
    assert not calls
    with pytest.raises(UserError, match=r"max_pixels=199999999"):
        check_frame_pixels(big, max_pixels=199_999_999)
    check_frame_pixels(big, max_pixels=200_000_000)  # the option raises the limit


def test_a_frame_whose_header_cannot_be_read_is_checked_once_decoded(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import cv2

    from bev360.data import frames

    path = tmp_path / "frame.png"
    assert cv2.imwrite(str(path), np.zeros((16, 32, 3), np.uint8))
    monkeypatch.setattr(frames, "image_header_size", lambda _path: None)  # a format no header reader knows
    frames.check_frame_pixels(path, max_pixels=100)  # nothing to judge before decoding
    item = frames.PredictFrames([path], image_size=(16, 32), max_pixels=100)[0]
    assert "image" not in item
    assert "32 × 16" in item["error"] and "max_pixels=100" in item["error"]
    assert "image" in frames.PredictFrames([path], image_size=(16, 32), max_pixels=512)[0]
