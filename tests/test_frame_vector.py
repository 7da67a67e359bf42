"""Frame vectors (135 numbers) and the 20-frame sampling rule, against worked answers."""

import numpy as np
import pytest

from runtime.core.facts import FRAME_VECTOR_LAYOUT, FRAME_VECTOR_LENGTH
from runtime.core.frame_vector import frame_vector, sample_indices


def test_layout_covers_135_numbers_without_gaps():
    spans = sorted(FRAME_VECTOR_LAYOUT.values())
    assert spans[0][0] == 0 and spans[-1][1] == FRAME_VECTOR_LENGTH == 135
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))


def test_worked_frame_vector():
    uv = np.zeros((42, 2), np.float32)
    z = np.zeros(42, np.float32)
    uv[0] = (640, 360); z[0] = 500         # left wrist
    uv[20] = (1280, 0); z[20] = 250        # left little tip
    uv[21] = (320, 720); z[21] = 1000      # right wrist
    v = frame_vector(uv, z, (1280, 720), box_xyxy=np.array([128, 72, 256, 144]), object_id=5)
    assert v.shape == (135,) and v.dtype == np.float32
    assert v[0:3].tolist() == pytest.approx([0.5, 0.5, 0.5])
    assert v[60:63].tolist() == pytest.approx([1.0, 0.0, 0.25])
    assert v[63:66].tolist() == pytest.approx([0.25, 1.0, 1.0])
    assert v[126:134].tolist() == pytest.approx([0.1, 0.1, 0.2, 0.1, 0.1, 0.2, 0.2, 0.2])
    assert v[134] == 5.0


def test_absent_hand_zeroed_only_when_asked():
    uv = np.full((42, 2), 100.0)
    z = np.full(42, 400.0)
    present = np.array([False, True])
    kept = frame_vector(uv, z, (1280, 720), present=present)
    zeroed = frame_vector(uv, z, (1280, 720), present=present, zero_absent=True)
    assert np.all(kept[:63] != 0) and np.all(zeroed[:63] == 0) and np.all(zeroed[63:126] == kept[63:126])


def test_no_object_gives_zero_box_and_label():
    v = frame_vector(np.zeros((42, 2)), np.zeros(42), (1280, 720))
    assert np.all(v[126:] == 0)


def test_uniform_sampling_is_truncated_float32_linspace():
    idx = sample_indices(100)
    assert idx.tolist() == [0, 5, 10, 15, 20, 26, 31, 36, 41, 46, 52, 57, 62, 67, 72, 78, 83, 88, 93, 99]
    assert sample_indices(20).tolist() == list(range(20))


def test_short_clip_rule_floor_i_t_over_20():
    assert sample_indices(7).tolist() == [(i * 7) // 20 for i in range(20)]
    assert sample_indices(7).tolist()[:8] == [0, 0, 0, 1, 1, 1, 2, 2]
    assert sample_indices(7, mode="random").tolist() == sample_indices(7).tolist()


def test_random_sampling_sorted_unique_in_range_and_seeded():
    a = sample_indices(98, mode="random", rng=np.random.default_rng(3))
    b = sample_indices(98, mode="random", rng=np.random.default_rng(3))
    assert a.tolist() == b.tolist() and len(set(a.tolist())) == 20
    assert np.all(np.diff(a) > 0) and a.min() >= 0 and a.max() < 98


def test_bad_sampling_requests():
    with pytest.raises(ValueError):
        sample_indices(0)
    with pytest.raises(ValueError):
        sample_indices(50, mode="middle")
