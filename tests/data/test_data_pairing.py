import numpy as np
import pytest

from perceptcore.data.framing import crop_box, fit_resize
from perceptcore.data.pairing import pair_with_joints


def test_interpolates_at_image_stamps():
    jt = np.arange(0, 2.0, 0.01)
    jp = np.stack([2 * jt + 1, -jt], axis=1)
    it = np.array([0.005, 0.033, 0.071, 0.1, 1.985])
    p = pair_with_joints(it, jt[::-1], jp[::-1], max_gap=0.05)  # sample order does not matter
    assert p.keep.all() and p.new_trajectory.tolist() == [True, False, False, False, False]
    np.testing.assert_allclose(p.states, np.stack([2 * it + 1, -it], axis=1), atol=1e-12)


def test_drops_images_outside_or_in_gaps_and_starts_trajectories():
    jt = np.concatenate([np.arange(0, 1.0, 0.01), np.arange(1.5, 2.0, 0.01)])
    jp = jt[:, None] ** 2
    it = np.array([-0.1, 0.2, 0.25, 1.2, 1.3, 1.6, 1.65, 2.5])
    p = pair_with_joints(it, jt, jp, max_gap=0.1)
    assert p.keep.tolist() == [False, True, True, False, False, True, True, False]
    assert p.new_trajectory.tolist() == [True, False, True, False]
    # Within a 10 ms sample interval, linear interpolation of t^2 errs by at most 2.5e-5.
    np.testing.assert_allclose(p.states[:, 0], it[p.keep] ** 2, atol=3e-5)


def test_joint_gap_between_kept_images_starts_a_trajectory():
    jt = np.array([0.0, 0.05, 0.10, 0.40, 0.45])
    it = np.array([0.06, 0.42])  # each has samples within 0.05 s; between them a 0.3 s gap
    p = pair_with_joints(it, jt, jt[:, None], max_gap=0.2)
    assert p.keep.all() and p.new_trajectory.tolist() == [True, True]


def test_exact_stamps_and_duplicates():
    jt = np.array([0.0, 1.0, 1.0, 2.0])
    jp = np.array([[0.0], [5.0], [7.0], [9.0]])  # the later of two samples with one stamp counts
    p = pair_with_joints(np.array([0.0, 1.0, 2.0]), jt, jp, max_gap=0.01)
    assert p.keep.all() and p.states[:, 0].tolist() == [0.0, 7.0, 9.0]


def test_unsorted_images_are_rejected():
    with pytest.raises(ValueError, match="increasing"):
        pair_with_joints(np.array([1.0, 0.5]), np.array([0.0, 2.0]), np.zeros((2, 1)), 1.0)


def test_fit_resize_cuts_the_largest_centred_box_of_the_size_s_aspect():
    image = np.zeros((40, 80, 3), np.uint8)
    image[:, 20:60] = 200  # the centre square
    out = fit_resize(image, (16, 16))
    assert out.shape == (16, 16, 3) and (out == 200).all()
    assert crop_box(40, 80, size=(30, 40)) == (13, 0, 53, 40), "the centred 4:3 box of a 2:1 frame"
    assert crop_box(480, 640, size=(60, 80)) == (0, 0, 640, 480), "a 4:3 frame is kept whole for a 4:3 size"
    assert crop_box(480, 640, size=(64, 64)) == (80, 0, 480, 480)
    assert crop_box(480, 640, size=(90, 80)) == (106, 0, 427, 480)  # taller than wide: cut at the sides
    assert crop_box(640, 480, size=(60, 80)) == (0, 140, 480, 360)  # a portrait frame: cut top and bottom
    assert fit_resize(np.zeros((480, 640, 3), np.uint8), (60, 80)).shape == (60, 80, 3)
