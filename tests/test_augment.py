import itertools

import cv2
import numpy as np
import pytest

from grasp_viz.augment import (
    BRIGHTNESS,
    CONTRAST,
    SATURATION,
    SHARPNESS,
    augment,
    center_crop,
    center_transform,
    crop_transform,
    invert,
    jitter_colour,
    random_transform,
    warp_grasps,
    warp_image,
)
from grasp_viz.geometry import angle_difference, corners_to_grasps, grasps_to_corners

BACKGROUND = (90, 110, 100)
FILL = (250, 20, 200)


def draw_grasp(image_size, grasp, supersample=8):
    """A plain image with ``grasp`` filled in FILL, anti-aliased.

    cv2.fillPoly snaps to whole pixels and includes the outline, so it is drawn on a grid
    ``supersample`` times finer (pixel centre x maps to (x + 0.5) * s - 0.5 there) and
    averaged down to the fraction of each pixel that the rectangle covers.
    """
    s = supersample
    corners = (grasps_to_corners(np.asarray(grasp, dtype=np.float64)) + 0.5) * s - 0.5
    fine = np.zeros((image_size[0] * s, image_size[1] * s), np.uint8)
    cv2.fillPoly(fine, [np.round(corners).astype(np.int32)], 255)
    cover = cv2.resize(fine, image_size[::-1], interpolation=cv2.INTER_AREA)[..., None] / 255.0
    image = cover * np.array(FILL) + (1 - cover) * np.array(BACKGROUND)
    return np.round(image).astype(np.uint8)


def coloured(image):
    """Pixels nearer to FILL than to BACKGROUND (after interpolation blends the edges)."""
    pixels = image.astype(np.int64)
    return np.abs(pixels - FILL).sum(-1) < np.abs(pixels - BACKGROUND).sum(-1)


def inside(grasp, image_size, margin):
    """Pixel centres inside ``grasp`` grown by ``margin`` px (shrunk if negative)."""
    x, y, w, h, theta = grasp
    ys, xs = np.mgrid[0:image_size[0], 0:image_size[1]]
    t = np.deg2rad(theta)
    along_u = (xs - x) * np.cos(t) - (ys - y) * np.sin(t)  # u = (cos t, -sin t)
    along_v = (xs - x) * np.sin(t) + (ys - y) * np.cos(t)  # v = (sin t, cos t)
    return (np.abs(along_u) <= w / 2 + margin) & (np.abs(along_v) <= h / 2 + margin)


def check_painted(image, grasp):
    """The coloured pixels of ``image`` are the rectangle ``grasp``, to about a pixel."""
    paint = coloured(image)
    grown, shrunk = inside(grasp, image.shape[:2], 1.0), inside(grasp, image.shape[:2], -1.0)
    assert shrunk.sum() > 300  # enough of the rectangle is in view to say anything
    assert (paint & grown).sum() >= 0.97 * paint.sum()
    assert (paint & shrunk).sum() >= 0.97 * shrunk.sum()
    # Sub-pixel: the painted pixels and the pixel centres inside the rectangle have the same
    # centroid (both clipped by the same window).
    exact = inside(grasp, image.shape[:2], 0.0)
    np.testing.assert_allclose(np.argwhere(paint).mean(0), np.argwhere(exact).mean(0), atol=0.15)


CASES = {
    # a 640x480 Cornell image at scale 1, and a 224x224 crop at 1/0.7; off-centre, rotated GTs
    "cornell": ((480, 640), 1.0, (380.0, 205.0, 80.0, 30.0, 25.0)),
    "crop": ((224, 224), 1 / 0.7, (135.0, 92.0, 50.0, 20.0, -35.0)),
}


def transforms(image_size, scale):
    """The extremes (every flip pair with +-15 deg and +-50 px) and 24 seeded random ones."""
    for flip_x, flip_y, sign in itertools.product([False, True], [False, True], [-1, 1]):
        yield crop_transform(image_size, scale=scale, shift=(50 * sign, -50 * sign),
                             angle=15 * sign, flip_x=flip_x, flip_y=flip_y)
    rng = np.random.default_rng(0)
    for _ in range(24):
        yield random_transform(rng, image_size, scale=scale)


@pytest.mark.parametrize("case", CASES)
def test_warped_image_and_warped_gt_agree(case):
    image_size, scale, grasp = CASES[case]
    image = draw_grasp(image_size, grasp)
    check_painted(image, grasp)  # the test's own drawing agrees with `inside`
    for matrix in transforms(image_size, scale):
        out = warp_image(image, matrix)
        assert out.shape == (320, 320, 3) and out.dtype == np.uint8
        check_painted(out, warp_grasps(np.array([grasp]), matrix)[0])


def test_center_transform_by_hand():
    matrix = center_transform((480, 640))  # the window x in [160, 480), y in [80, 400)
    np.testing.assert_allclose(matrix, [[1, 0, -160], [0, 1, -80]], atol=1e-12)
    np.testing.assert_allclose(warp_grasps(np.array([[320.0, 240, 40, 20, 30]]), matrix),
                               [[160, 160, 40, 20, 30]], atol=1e-9)
    image = np.arange(480 * 640 * 3, dtype=np.uint32).reshape(480, 640, 3).astype(np.uint8)
    np.testing.assert_array_equal(warp_image(image, matrix), image[80:400, 160:480])


def test_a_translation_moves_grasps_as_their_corners_move():
    # warp_grasps takes a short cut for translations (centres only); it must give what moving
    # the four corners gives, angles normalised to [-90, 90) and sides positive as that does.
    rng = np.random.default_rng(0)
    grasps = np.column_stack([rng.uniform(-50, 700, (200, 2)), rng.uniform(-80, 80, (200, 2)),
                              rng.uniform(-400, 400, 200)])
    grasps[:3, 4] = [90.0, -90.0, 270.0]  # the period's ends
    matrix = np.array([[1.0, 0, -160.25], [0, 1, 80.5]])
    by_corners = corners_to_grasps(grasps_to_corners(grasps) + matrix[:, 2])
    moved = warp_grasps(grasps, matrix)
    np.testing.assert_allclose(moved[:, :4], by_corners[:, :4], atol=1e-9)
    assert (angle_difference(moved[:, 4], by_corners[:, 4]) < 1e-9).all()
    assert ((moved[:, 4] >= -90) & (moved[:, 4] < 90)).all()
    np.testing.assert_allclose(moved[:3, 4], [-90, -90, -90])


def test_center_transform_of_a_224_crop_fills_the_window():
    matrix = center_transform((224, 224), scale=1 / 0.7)
    # The crop's outer pixel edges (-0.5 and 223.5) land on the window's (-0.5 and 319.5).
    edges = np.array([[-0.5, -0.5], [223.5, 223.5]])
    np.testing.assert_allclose(edges @ matrix[:, :2].T + matrix[:, 2], [[-0.5, -0.5], [319.5, 319.5]])
    moved = warp_grasps(np.array([[111.5, 111.5, 70, 14, 20]]), matrix)
    np.testing.assert_allclose(moved, [[159.5, 159.5, 100, 20, 20]], atol=1e-9)


def test_flips_mirror_theta_and_map_x_to_w_minus_1_minus_x():
    grasp = np.array([[320.0, 240, 40, 20, 30]])
    # flip_x: x -> 639 - 320 = 319, minus the window's 160.
    np.testing.assert_allclose(warp_grasps(grasp, crop_transform((480, 640), flip_x=True)),
                               [[159, 160, 40, 20, -30]], atol=1e-9)
    # flip_y: y -> 479 - 240 = 239, minus the window's 80.
    np.testing.assert_allclose(warp_grasps(grasp, crop_transform((480, 640), flip_y=True)),
                               [[160, 159, 40, 20, -30]], atol=1e-9)


def test_positive_angle_turns_counter_clockwise_on_screen():
    matrix = crop_transform((480, 640), angle=10)
    centre = [319.5, 239.5]  # the image centre stays at the window centre
    np.testing.assert_allclose(warp_grasps(np.array([[*centre, 40, 20, 0]]), matrix),
                               [[159.5, 159.5, 40, 20, 10]], atol=1e-9)
    # By 90 deg, a point right of the centre goes above it (smaller y: y points down).
    matrix = crop_transform((480, 640), angle=90)
    np.testing.assert_allclose(matrix[:, :2] @ [419.5, 239.5] + matrix[:, 2], [159.5, 59.5], atol=1e-9)


def test_drop_rule_keeps_gts_whose_centre_is_in_the_window():
    image = np.zeros((480, 640, 3), np.uint8)
    grasps = np.array([
        [150.0, 240, 40, 20, 0],  # centre at x = -10: dropped
        [170.0, 240, 40, 20, 0],  # centre at x = 10, left corners at x = -10: kept
        [160.0, 80, 40, 20, 0],  # centre on (0, 0): kept
        [479.9, 240, 40, 20, 0],  # x = 319.9: kept
        [480.0, 240, 40, 20, 0],  # x = 320: dropped
        [320.0, 400, 40, 20, 0],  # y = 320: dropped
    ])
    _, kept_grasps, kept, matrix = center_crop(image, grasps)
    np.testing.assert_array_equal(kept, [False, True, True, True, False, False])
    np.testing.assert_allclose(kept_grasps, warp_grasps(grasps, matrix)[kept])
    assert (grasps_to_corners(kept_grasps[:1])[..., 0] < 0).any()


def test_drop_rule_after_a_shift():
    grasp = np.array([[200.0, 240, 40, 20, 0]])
    assert crop_transform((480, 640), shift=(0, 0)) @ [200, 240, 1] == pytest.approx([40, 160])
    moved = warp_grasps(grasp, crop_transform((480, 640), shift=(-50, 0)))  # x = 40 - 50
    np.testing.assert_allclose(moved[:, :2], [[-10, 160]], atol=1e-9)


def test_invert_round_trip():
    rng = np.random.default_rng(1)
    grasps = np.stack([rng.uniform(0, 640, 50), rng.uniform(0, 480, 50), rng.uniform(5, 100, 50),
                       rng.uniform(5, 40, 50), rng.uniform(-90, 90, 50)], -1)
    for scale in (1.0, 1 / 0.7):
        for _ in range(20):
            matrix = random_transform(rng, (480, 640), scale=scale)
            back = warp_grasps(warp_grasps(grasps, matrix), invert(matrix))
            np.testing.assert_allclose(back[:, :4], grasps[:, :4], atol=1e-9)
            assert angle_difference(back[:, 4], grasps[:, 4]).max() < 1e-9


def test_random_transform_ranges():
    rng = np.random.default_rng(2)
    centre_in = np.array([319.5, 239.5, 1])
    dets = []
    for _ in range(400):
        matrix = random_transform(rng, (480, 640), scale=1 / 0.7)
        shift = matrix @ centre_in - 159.5  # where the image centre went
        assert np.abs(shift).max() <= 50
        linear = matrix[:, :2]
        assert abs(np.linalg.det(linear)) == pytest.approx(1 / 0.49)
        assert np.degrees(np.arctan2(abs(linear[0, 1]), abs(linear[0, 0]))) <= 15 + 1e-9
        dets.append(np.linalg.det(linear))
    assert 0.4 < np.mean(np.array(dets) < 0) < 0.6  # exactly one flip: probability 1/2
    no_flip = [random_transform(rng, (480, 640), flip=False) for _ in range(50)]
    assert all(np.linalg.det(m[:, :2]) > 0 for m in no_flip)


def textured_image(seed=0):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 256, (320, 320, 3), dtype=np.uint8), (5, 5), 0)


def test_jitter_keeps_shape_changes_pixels_and_is_seeded():
    image = textured_image()
    out = jitter_colour(image, np.random.default_rng(5))
    assert out.shape == image.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - image).mean() > 1
    np.testing.assert_array_equal(out, jitter_colour(image, np.random.default_rng(5)))
    assert not np.array_equal(out, jitter_colour(image, np.random.default_rng(6)))


def jitter_reference(image, rng):
    """jitter_colour written step by step in float, as PIL's ImageEnhance would do it."""
    sharp, bright, sat, contrast = (rng.uniform(*r) for r in (SHARPNESS, BRIGHTNESS, SATURATION, CONTRAST))
    x = image.astype(np.float64)
    blurred = cv2.GaussianBlur(image, (3, 3), 0).astype(np.float64)
    x = np.clip(blurred + sharp * (x - blurred), 0, 255)
    x = x * bright
    grey = x.mean(-1, keepdims=True)
    x = grey + sat * (x - grey)
    x = x.mean() + contrast * (x - x.mean())
    return np.clip(np.round(x), 0, 255)


def test_jitter_matches_the_step_by_step_reference():
    image = textured_image(3)
    for seed in range(10):
        out = jitter_colour(image, np.random.default_rng(seed))
        assert np.abs(out - jitter_reference(image, np.random.default_rng(seed))).max() <= 1


def test_jitter_of_a_flat_grey_image_is_only_brightness():
    image = np.full((32, 32, 3), 100, np.uint8)  # no edges, no colour, no contrast to change
    out = jitter_colour(image, np.random.default_rng(4))
    assert (out == out[0, 0, 0]).all() and 75 <= out[0, 0, 0] <= 125


def test_augment_uses_one_transform_for_image_and_gts():
    image = draw_grasp((480, 640), CASES["cornell"][2])
    grasps = np.array([CASES["cornell"][2], [5.0, 5, 20, 10, 0], [600.0, 400, 30, 10, 45]])
    out, kept_grasps, kept = augment(image, grasps, np.random.default_rng(7))
    assert out.shape == (320, 320, 3) and out.dtype == np.uint8 and kept.shape == (3,)
    matrix = random_transform(np.random.default_rng(7), (480, 640))  # the same first draws
    moved = warp_grasps(grasps, matrix)
    np.testing.assert_allclose(kept_grasps, moved[kept])
    assert kept[0] and not kept[1:].any()  # the far corners leave any +-50 px crop


def test_augment_without_shift_or_rotation_only_flips_about_the_centre():
    image = np.zeros((480, 640, 3), np.uint8)
    # (329.5, 239.5) is 10 px right of the image centre (319.5, 239.5), at a crop-centre row
    grasps = np.array([[319.5, 239.5, 40, 20, 30.0], [329.5, 239.5, 40, 20, 30.0]])
    rng = np.random.default_rng(3)
    xs = set()
    for _ in range(20):
        _, moved, kept = augment(image, grasps, rng, max_shift=0.0, max_angle=0.0)
        assert kept.all()
        np.testing.assert_allclose(moved[0, :2], [159.5, 159.5], atol=1e-9)
        np.testing.assert_allclose(moved[1, 1], 159.5, atol=1e-9)
        np.testing.assert_allclose(np.abs(moved[:, 4]), 30.0, atol=1e-9)  # only flips change theta
        xs.add(round(moved[1, 0], 6))
    assert xs == {169.5, 149.5}  # kept side or mirrored, never shifted
    _, moved, _ = augment(image, grasps, np.random.default_rng(3), max_shift=80.0, max_angle=30.0)
    assert np.abs(moved[0, :2] - 159.5).max() > 1  # the default ranges move the centre


def test_empty_and_bad_inputs():
    image = np.zeros((480, 640, 3), np.uint8)
    out, grasps, kept = augment(image, np.zeros((0, 5)), np.random.default_rng(0))
    assert out.shape == (320, 320, 3) and grasps.shape == (0, 5) and kept.shape == (0,)
    with pytest.raises(ValueError, match="uint8"):
        augment(image.astype(np.float32), np.zeros((0, 5)), np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        center_crop(image, np.zeros((3, 4)))
