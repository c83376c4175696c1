import cv2
import numpy as np
import pytest
import torch

from grasp_viz.geometry import (
    contains,
    angle_difference,
    corners_to_grasps,
    directions,
    grasps_to_corners,
    half_extents,
    intersection_areas,
    jaccard,
    jaccard_bound,
    normalize_angle,
)


def random_grasps(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([
        rng.uniform(0, 640, n), rng.uniform(0, 480, n),
        rng.uniform(5, 100, n), rng.uniform(5, 40, n), rng.uniform(-90, 90, n),
    ], -1)


def same_point_set(a, b, tol):
    """Corners (4, 2) equal as a set (the order of a rectangle's corners may differ)."""
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return (d.min(axis=1) < tol).all() and (d.min(axis=0) < tol).all()


def test_worked_example_from_the_docstring():
    corners = grasps_to_corners(np.array([100.0, 50, 40, 10, 30]))
    expected = [[80.179, 55.670], [114.821, 35.670], [119.821, 44.330], [85.179, 64.330]]
    np.testing.assert_allclose(corners, expected, atol=1e-3)


def test_theta_is_counter_clockwise_on_screen():
    # theta = 45: the opening edge p0->p1 goes right and *up* on screen (smaller y).
    p0, p1, p2, _ = grasps_to_corners(np.array([0.0, 0, 10, 4, 45]))
    np.testing.assert_allclose(p1 - p0, [10 / 2**0.5, -10 / 2**0.5])
    np.testing.assert_allclose(p2 - p1, [4 / 2**0.5, 4 / 2**0.5])  # jaw edge: right and down


@pytest.mark.parametrize("theta, expected", [(90, -90), (-90, -90), (210, 30), (-150, 30), (180, 0), (89.5, 89.5)])
def test_normalize_angle_known_values(theta, expected):
    assert normalize_angle(theta) == pytest.approx(expected)


def test_normalize_angle_range_numpy_and_torch():
    theta = np.linspace(-1000, 1000, 10001)
    out = normalize_angle(theta)
    assert out.min() >= -90 and out.max() < 90
    np.testing.assert_allclose(np.cos(np.deg2rad(2 * out)), np.cos(np.deg2rad(2 * theta)), atol=1e-9)
    t = normalize_angle(torch.tensor([90.0, 270.0, -91.0]))
    assert torch.allclose(t, torch.tensor([-90.0, -90.0, 89.0]))


@pytest.mark.parametrize("a, b, expected", [(89, -89, 2), (0, 90, 90), (10, 190, 0), (-80, 80, 20), (30, 0, 30)])
def test_angle_difference_mod_180(a, b, expected):
    assert angle_difference(a, b) == pytest.approx(expected)
    assert angle_difference(b, a) == pytest.approx(expected)


def test_angle_difference_range():
    rng = np.random.default_rng(1)
    d = angle_difference(rng.uniform(-500, 500, 1000), rng.uniform(-500, 500, 1000))
    assert d.min() >= 0 and d.max() <= 90


def test_grasp_corner_round_trip_numpy():
    g = random_grasps(500)
    back = corners_to_grasps(grasps_to_corners(g))
    np.testing.assert_allclose(back[:, :4], g[:, :4], atol=1e-4)
    assert angle_difference(back[:, 4], g[:, 4]).max() < 1e-6


def test_corner_grasp_corner_round_trip_for_rectangles():
    corners = grasps_to_corners(random_grasps(500, seed=3))
    back = grasps_to_corners(corners_to_grasps(corners))
    assert np.abs(back - corners).max() < 1e-4


def test_round_trip_torch_matches_numpy():
    g = random_grasps(50, seed=2)
    corners_t = grasps_to_corners(torch.tensor(g))
    assert isinstance(corners_t, torch.Tensor) and corners_t.shape == (50, 4, 2)
    np.testing.assert_allclose(corners_t.numpy(), grasps_to_corners(g), atol=1e-9)
    back = corners_to_grasps(corners_t)
    np.testing.assert_allclose(back.numpy(), corners_to_grasps(grasps_to_corners(g)), atol=1e-9)


def test_batched_shapes():
    g = random_grasps(12).reshape(3, 4, 5)
    assert grasps_to_corners(g).shape == (3, 4, 4, 2)
    assert corners_to_grasps(grasps_to_corners(g)).shape == (3, 4, 5)
    assert grasps_to_corners(np.zeros((0, 5))).shape == (0, 4, 2)


def test_grasp_equals_itself_turned_180_degrees():
    g = random_grasps(20, seed=4)
    turned = g.copy()
    turned[:, 4] += 180
    for a, b in zip(grasps_to_corners(g), grasps_to_corners(turned)):
        assert same_point_set(a, b, 1e-6)
    back = corners_to_grasps(grasps_to_corners(turned))
    np.testing.assert_allclose(back, corners_to_grasps(grasps_to_corners(g)), atol=1e-6)


def test_counter_clockwise_corner_order_projects_to_the_same_grasp():
    g = random_grasps(20, seed=5)
    cw = grasps_to_corners(g)
    # The same rectangle listed the other way round, starting from p1: p1, p0, p3, p2.
    ccw = cw[:, [1, 0, 3, 2]]
    back = corners_to_grasps(ccw)
    np.testing.assert_allclose(back[:, :4], g[:, :4], atol=1e-6)
    assert angle_difference(back[:, 4], g[:, 4]).max() < 1e-6


def test_parallelogram_projection_by_hand():
    # p0 (0,0) -> p1 (4,0) is the opening; the jaw edges lean by (1, 2).
    quad = np.array([[0.0, 0], [4, 0], [5, 2], [1, 2]])
    x, y, w, h, theta = corners_to_grasps(quad)
    # centre = mean of corners; w = |p0p1| = 4; h = the jaws' extent across the opening = 2
    # (area 8 kept); theta = 0 (opening along +x).
    assert (x, y, w, h) == pytest.approx((2.5, 1.0, 4.0, 2.0))
    assert theta == pytest.approx(0.0)


def test_hand_clicked_quad_projection_by_hand():
    # A 10 x 4 rectangle at theta = 0 whose p2 was clicked 1 px too far right: the opening
    # edges are (10, 0) and (11, 0) -> w = 10.5; jaws (1, 4) and (0, 4) -> h = 4; the
    # centre is the corner mean (5.25, 2); the mean opening (10.5, 0) keeps theta = 0.
    quad = np.array([[0.0, 0], [10, 0], [11, 4], [0, 4]])
    assert corners_to_grasps(quad) == pytest.approx([5.25, 2.0, 10.5, 4.0, 0.0])


def test_real_style_quad_noise_projects_close_to_the_rectangle():
    rng = np.random.default_rng(7)
    g = random_grasps(200, seed=7)
    g[:, 2:4] += 20  # keep edges long relative to the click noise
    noisy = grasps_to_corners(g) + rng.normal(0, 0.5, (200, 4, 2))
    back = corners_to_grasps(noisy)
    assert np.abs(back[:, :4] - g[:, :4]).max() < 2.0
    assert angle_difference(back[:, 4], g[:, 4]).max() < 3.0


# --- Jaccard, with answers worked out by hand -------------------------------------------

def test_jaccard_identical_is_one():
    g = np.array([[50.0, 60, 30, 10, 17]])
    assert jaccard(g, g)[0, 0] == pytest.approx(1.0)


def test_jaccard_2x1_against_itself_turned_90_degrees_is_one_third():
    # The cross: intersection 1 x 1 = 1, union 2 + 2 - 1 = 3.
    a = np.array([[0.0, 0, 2, 1, 0]])
    b = np.array([[0.0, 0, 2, 1, 90]])
    assert jaccard(a, b)[0, 0] == pytest.approx(1 / 3)


def test_jaccard_half_overlap_shift_is_one_third():
    # Shift a 2 x 1 by 1 along its length: intersection 1, union 3.
    a = np.array([[0.0, 0, 2, 1, 0]])
    b = np.array([[1.0, 0, 2, 1, 0]])
    assert jaccard(a, b)[0, 0] == pytest.approx(1 / 3)


def test_jaccard_disjoint_is_zero_and_180_degrees_is_one():
    a = np.array([[0.0, 0, 2, 1, 25]])
    assert jaccard(a, np.array([[10.0, 0, 2, 1, 25]]))[0, 0] == 0.0
    assert jaccard(a, np.array([[0.0, 0, 2, 1, 205]]))[0, 0] == pytest.approx(1.0)
    assert jaccard(a, np.array([[0.0, 0, 2, 1, -155]]))[0, 0] == pytest.approx(1.0)


def test_jaccard_touching_circumcircles_are_still_computed():
    # Centres 2.1 apart, both 2 x 1 along x: circumradius 1.118 each, so the pair is a
    # candidate; the rectangles overlap by 0 in x (gap 0.1) -> 0.
    a = np.array([[0.0, 0, 2, 1, 0]])
    assert jaccard(a, np.array([[2.1, 0, 2, 1, 0]]))[0, 0] == 0.0
    # Turned 90: a 2 x 1 cross-piece at distance 1.4 overlaps in a 0.1 x 1 sliver... of
    # a: x in [-1, 1]; b (1 wide along x, 2 along y) at x = 1.4: x in [0.9, 1.9] -> 0.1 x 1.
    b = np.array([[1.4, 0, 2, 1, 90]])
    assert jaccard(a, b)[0, 0] == pytest.approx(0.1 / (4 - 0.1))


def test_jaccard_matrix_shape_symmetry_range_and_empty():
    a, b = random_grasps(30, seed=8), random_grasps(20, seed=9)
    a[:, :2] = a[:, :2] / 8 + 200  # crowd them so many overlap
    b[:, :2] = b[:, :2] / 8 + 200
    m = jaccard(a, b)
    assert m.shape == (30, 20)
    np.testing.assert_allclose(m, jaccard(b, a).T, atol=1e-12)
    assert (m >= 0).all() and (m <= 1).all() and (m > 0).sum() > 50
    assert jaccard(np.zeros((0, 5)), b).shape == (0, 20)
    assert jaccard(a, np.zeros((0, 5))).shape == (30, 0)
    assert jaccard(torch.tensor(a), torch.tensor(b)) == pytest.approx(m)
    where = np.random.default_rng(3).random((30, 20)) < 0.3  # only some pairs: the rest are 0
    np.testing.assert_array_equal(jaccard(a, b, where=where), np.where(where, m, 0.0))


def _cv2_rect(g):
    # OpenCV's RotatedRect angle turns the width edge clockwise on screen; ours is
    # counter-clockwise, so the sign flips at this edge of the code.
    return ((float(g[0]), float(g[1])), (float(g[2]), float(g[3])), float(-g[4]))


def test_jaccard_bound_by_hand():
    square = np.array([[0.0, 0, 10, 10, 0]])
    # aligned: the bound is the Jaccard index; half a square's overlap is 50 / 150
    assert jaccard_bound(square, [[5.0, 0, 10, 10, 0]])[0, 0] == pytest.approx(1 / 3)
    assert jaccard_bound([[0.0, 0, 2, 1, 0]], [[0.0, 0, 2, 1, 90]])[0, 0] == pytest.approx(1 / 3)  # 1 x 1 of 2 + 2 - 1
    # turned by 45 deg: the turned square spans 14.1 px on each axis, the bound is the whole
    # square (1) where the exact index is the octagon's 82.8 over 117.2
    turned, octagon = [[0.0, 0, 10, 10, 45]], 100 * (2 * 2 ** 0.5 - 2)  # 4 corners of 2.07^2 cut off
    assert jaccard_bound(square, turned)[0, 0] == pytest.approx(1.0)
    assert jaccard(square, turned)[0, 0] == pytest.approx(octagon / (200 - octagon))
    assert jaccard_bound(square, [[20.0, 0, 10, 10, 30]]) == 0.0  # apart along u
    assert jaccard_bound(square, [[0.0, 0, 0, 0, 0]]) == 0.0  # a grasp of no area


def test_jaccard_bound_is_above_jaccard_and_exact_where_aligned():
    a, b = random_grasps(200, seed=21), random_grasps(200, seed=22)
    b[:, :2] = a[:, :2] + np.random.default_rng(23).normal(0, 15, (200, 2))
    exact, bound = jaccard(a, b), jaccard_bound(a, b)
    assert bound.shape == (200, 200) and (bound <= 1).all() and (exact > 0).sum() > 500
    assert (bound >= exact - 1e-12).all()
    assert (np.diag(bound) - np.diag(exact)).max() > 0.1  # a bound, not the index: turned pairs differ
    b[:, 4] = a[:, 4] + 90 * np.random.default_rng(24).integers(-2, 3, 200)  # aligned: 0, +-90, +-180 deg apart
    np.testing.assert_allclose(np.diag(jaccard_bound(a, b)), np.diag(jaccard(a, b)), atol=1e-9)


def test_corners_agree_with_cv2_box_points():
    for g in random_grasps(50, seed=10):
        assert same_point_set(cv2.boxPoints(_cv2_rect(g)), grasps_to_corners(g), 1e-3)


def test_jaccard_agrees_with_cv2_on_random_rectangles():
    """Cross-check against cv2.rotatedRectangleIntersection.

    Excluded: near-identical pairs (Jaccard > 0.95: opencv#21659 gives wrong areas there)
    and collinear edges (opencv#23546), which continuous random angles and centres hit with
    probability zero; pairs without intersection are compared as 0.
    """
    a, b = random_grasps(300, seed=11), random_grasps(300, seed=12)
    b[:, :2] = a[:, :2] + np.random.default_rng(13).normal(0, 15, (300, 2))
    ours = np.diag(jaccard(a, b))
    compared = 0
    for g, h, j in zip(a, b, ours):
        if j > 0.95:
            continue
        kind, pts = cv2.rotatedRectangleIntersection(_cv2_rect(g), _cv2_rect(h))
        inter = 0.0 if pts is None else cv2.contourArea(cv2.convexHull(pts))
        ref = inter / (g[2] * g[3] + h[2] * h[3] - inter)
        assert j == pytest.approx(ref, abs=1e-4)
        compared += 1
    assert compared > 250 and (ours > 0).sum() > 100


def test_intersection_areas_agree_with_shapely_where_edges_meet_exactly():
    """Random pairs, and the degenerate families the clipping must not double count or lose:
    identical rectangles, one inside another along two shared edges, two touching along an
    edge (area 0), and one shifted along its own edges; by hand, a 40 x 20 inside a 20 x 20."""
    import shapely

    rng = np.random.default_rng(21)
    a = random_grasps(500, seed=22)
    b = random_grasps(500, seed=23)
    b[:, :2] = a[:, :2] + rng.normal(0, 15, (500, 2))
    b[:100] = a[:100]  # identical
    b[100:200] = a[100:200] * [1, 1, 0.5, 1, 1]  # half as wide about the same centre: shared long edges
    a[200:300, 4] = b[200:300, 4] = 0.0
    b[200:300, :4] = a[200:300, :4]
    b[200:300, 0] += a[200:300, 2]  # touching along a jaw edge
    b[300:400] = a[300:400]
    b[300:400, 0] += 3.0 * np.cos(np.radians(a[300:400, 4]))  # shifted along the opening
    b[300:400, 1] -= 3.0 * np.sin(np.radians(a[300:400, 4]))
    ca, cb = grasps_to_corners(a), grasps_to_corners(b)
    reference = shapely.area(shapely.intersection(shapely.polygons(ca), shapely.polygons(cb)))
    np.testing.assert_allclose(intersection_areas(ca, cb), reference, rtol=1e-9, atol=1e-9)
    assert (reference[200:300] < 1e-9).all() and (reference[400:] > 0).sum() > 50
    inside = grasps_to_corners(np.array([[100.0, 100, 40, 20, 30], [100.0, 100, 20, 20, 30]]))
    assert intersection_areas(inside[:1], inside[1:]) == pytest.approx([400.0], abs=1e-9)


def test_contains_by_hand():
    # A 10 x 4 grasp at (0, 0) turned 90 deg: it spans x in [-2, 2] and y in [-5, 5].
    g = np.array([[0.0, 0, 10, 4, 90], [100.0, 0, 10, 4, 0]])
    assert contains(g, (1.9, -4.9)).tolist() == [True, False]
    assert contains(g, (4.0, 0.0)).tolist() == [False, False]
    assert contains(g, (104.9, 1.9)).tolist() == [False, True]
    assert contains(np.zeros((0, 5)), (0, 0)).shape == (0,)


def test_contains_agrees_with_shapely_on_random_points():
    import shapely

    g = random_grasps(40, seed=20)
    polygons = shapely.polygons(grasps_to_corners(g))
    rng = np.random.default_rng(21)
    for p in np.column_stack([rng.uniform(0, 640, 200), rng.uniform(0, 480, 200)]):
        assert (contains(g, p) == shapely.contains_xy(polygons, *p)).all()


def test_grasp_from_opening_by_hand():
    from grasp_viz.geometry import grasp_from_opening

    # from (10, 20) to (40, -10): 30 right and 30 up on screen -> 45 deg, w = 30 sqrt 2
    g = grasp_from_opening((10, 20), (40, -10), 12)
    assert g.tolist() == pytest.approx([25, 5, 30 * 2**0.5, 12, 45])
    p0, p1 = grasps_to_corners(g)[:2]
    assert (p1 - p0).tolist() == pytest.approx([30, -30])  # p0 -> p1 is the opening, as dragged
    assert grasp_from_opening((0, 0), (-10, 0), 5)[4] == pytest.approx(0)  # 180 deg is 0


def test_half_extents_by_hand_and_as_the_corners_span():
    assert half_extents(np.array([0.0, 0, 10, 4, 90])).tolist() == pytest.approx([2, 5])
    assert half_extents(np.array([0.0, 0, 10, 4, 0])).tolist() == pytest.approx([5, 2])
    # a 2 x 2 square turned by 45 deg spans its diagonal, 2 sqrt 2, on both axes
    assert half_extents(np.array([3.0, 1, 2, 2, 45])).tolist() == pytest.approx([2 ** 0.5] * 2)
    rng = np.random.default_rng(0)
    grasps = np.column_stack([rng.normal(0, 50, (200, 2)), rng.uniform(-40, 60, (200, 2)), rng.uniform(-90, 90, 200)])
    corners = grasps_to_corners(grasps)  # (200, 4, 2)
    reach = half_extents(grasps)
    np.testing.assert_allclose(grasps[:, :2] - reach, corners.min(axis=1), atol=1e-9)
    np.testing.assert_allclose(grasps[:, :2] + reach, corners.max(axis=1), atol=1e-9)
    assert torch.allclose(half_extents(torch.from_numpy(grasps)), torch.from_numpy(reach))


def test_directions_are_the_corners_edges_over_their_lengths():
    # The docstring's example: theta = 90 opens up the screen, jaws along x.
    u, v = directions(np.array([0.0, 0, 10, 4, 90]))
    np.testing.assert_allclose(u, [0, -1], atol=1e-12)
    np.testing.assert_allclose(v, [1, 0], atol=1e-12)
    rng = np.random.default_rng(0)
    g = np.column_stack([rng.uniform(0, 640, 50), rng.uniform(0, 480, 50), rng.uniform(5, 80, 50),
                         rng.uniform(5, 40, 50), rng.uniform(-90, 90, 50)])
    corners = grasps_to_corners(g)
    u, v = directions(g)
    np.testing.assert_allclose(u * g[:, 2:3], corners[:, 1] - corners[:, 0], atol=1e-9)  # p0 -> p1: the opening
    np.testing.assert_allclose(v * g[:, 3:4], corners[:, 2] - corners[:, 1], atol=1e-9)  # p1 -> p2: the jaw
    tu, tv = directions(torch.as_tensor(g))
    assert isinstance(tu, torch.Tensor) and torch.allclose(tv, torch.as_tensor(v))
