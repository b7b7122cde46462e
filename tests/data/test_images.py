import numpy as np
import pytest
import torch

from bev360.data.images import raw_to_upright, upright_to_raw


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
    cv2 = pytest.importorskip("cv2")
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
    with pytest.raises(TypeError):
        raw_to_upright([[0, 0]])
