import numpy as np
import pytest

from grasp_viz.geometry import angle_difference, jaccard
from grasp_viz.metric import (accuracy, agree, agree_first, images_correct, is_correct, overlap, paper_tables,
                              top1_overlaps)

GT = np.array([[100.0, 100, 40, 20, 0]])


def shifted(dx, dtheta=0.0, g=GT[0]):
    return np.array([g[0] + dx, g[1], g[2], g[3], g[4] + dtheta])


def test_identical_prediction_is_correct():
    assert is_correct(GT, GT).tolist() == [True]


def test_angle_test_is_strict_and_mod_180():
    # Angle difference exactly 30 is not "< 30"; 29.9 is; 180 + 10 is 10.
    assert not is_correct(shifted(0, 30), GT)[0]
    assert is_correct(shifted(0, 29.9), GT)[0]
    assert is_correct(shifted(0, 190), GT)[0]
    assert is_correct(shifted(0, 30), GT, angle_threshold=30.01)[0]


def test_jaccard_threshold_is_an_argument():
    # Shift a 40 x 20 by 20 along its length: intersection 400, union 1200 -> 1/3.
    p = shifted(20)
    assert jaccard(p[None], GT)[0, 0] == pytest.approx(1 / 3)
    assert is_correct(p, GT, jaccard_threshold=0.30)[0]
    assert not is_correct(p, GT, jaccard_threshold=0.34)[0]


def test_both_tests_must_hold_for_one_single_gt():
    pred = np.array([0.0, 0, 20, 20, 0])
    turned = np.array([0.0, 0, 20, 20, 45])  # overlaps a lot, but 45 deg off
    far = np.array([100.0, 0, 20, 20, 0])  # right angle, no overlap
    o = overlap(pred, np.stack([turned, far]))
    assert o.jaccard[0, 0] > 0.25 and o.angle[0, 0] == pytest.approx(45)
    assert o.jaccard[0, 1] == 0 and o.angle[0, 1] == 0
    assert not o.correct()[0]
    assert o.correct(angle_threshold=46)[0]


def test_no_prediction_or_no_ground_truth_is_wrong():
    o = top1_overlaps([None, GT[0]], [GT, np.zeros((0, 5))])
    assert accuracy(o) == 0.0


def test_paper_tables_on_a_hand_built_set():
    # Four images, each with the single GT above:
    #   a: exact -> correct everywhere;
    #   b: shifted by 20 -> Jaccard 1/3: correct at 20/25/30 %, not at 35 %;
    #   c: turned 22 deg -> Jaccard ~0.56, correct at 30/25 deg, not at 20/15/10;
    #   d: shifted by 100 -> never correct.
    preds = [GT[0], shifted(20), shifted(0, 22), shifted(100)]
    tables = paper_tables(top1_overlaps(preds, [GT] * 4))
    assert tables["jaccard"] == pytest.approx({0.20: 0.75, 0.25: 0.75, 0.30: 0.75, 0.35: 0.5})
    assert tables["angle"] == pytest.approx({30.0: 0.75, 25.0: 0.75, 20.0: 0.5, 15.0: 0.5, 10.0: 0.5})


def test_mismatched_lengths_raise():
    with pytest.raises(ValueError, match="2 predictions for 1 images"):
        top1_overlaps([GT[0], GT[0]], [GT])


def test_images_correct_is_the_metric_of_each_image_at_once():
    gts = np.array([[100.0, 100, 40, 20, 0], [200.0, 100, 40, 20, 90]])
    tops = [gts[0], gts[1] + [0, 0, 0, 0, 40], None, gts[0] + [30, 0, 0, 0, 0]]  # right, 40 deg off, none, far
    overlaps = [overlap(np.zeros((0, 5)) if t is None else t, gts) for t in tops]
    assert images_correct(overlaps).tolist() == [True, False, False, False]
    assert images_correct(overlaps, angle_threshold=45).tolist() == [True, True, False, False]
    assert images_correct([]).tolist() == []
    rng = np.random.default_rng(0)  # and the per-image rule on random ones, at several thresholds
    many = [overlap(np.c_[rng.uniform(90, 110, 2)[None], [[40, 20, rng.uniform(-30, 30)]]], gts) for _ in range(50)]
    for j, a in ((0.25, 30), (0.5, 10), (0.1, 45)):
        assert images_correct(many, j, a).tolist() == [bool(o.correct(j, a).any()) for o in many]


def test_agree_by_hand_and_agree_first_is_agree_on_half_the_pairs():
    grasps = np.array([[100, 100, 40, 20, 0],  # 0
                       [102, 100, 40, 20, 10],  # 1: 2 px and 10 deg from 0 (Jaccard 0.78)
                       [100, 100, 40, 20, 20],  # 2: 20 deg from 0 (over 15), 10 from 1
                       [112, 100, 40, 20, 0],  # 3: 12 px along 0: Jaccard 28 / 52, over 0.5; from 1 too
                       [116, 100, 40, 20, 0],  # 4: 16 px along 0: Jaccard 24 / 56, under
                       [100, 100, 40, 20, 179]])  # 5: 1 deg from 0 across +-90
    expected = np.array([[1, 1, 0, 1, 0, 1], [1, 1, 1, 1, 0, 1], [0, 1, 1, 0, 0, 0]], dtype=bool)
    assert (agree(grasps[:3], grasps) == expected).all()
    assert (agree(grasps[:3], grasps, where=np.eye(3, 6, dtype=bool)) == np.eye(3, 6, dtype=bool)).all()
    assert (agree_first(grasps, 3) == expected).all()
    rng = np.random.default_rng(0)  # a crowd of near copies, as a prediction's best candidates are
    crowd = np.column_stack([rng.normal(160, 4, 20), rng.normal(160, 4, 20), rng.uniform(30, 50, 20),
                             rng.uniform(15, 25, 20), rng.normal(0, 10, 20)])
    for k in (1, 10, 20, 25):
        assert (agree_first(crowd, k) == agree(crowd[:k], crowd)).all()
    assert 0.2 < agree(crowd, crowd).mean() < 0.8  # the crowd is neither all one grasp nor none


def test_agree_is_the_rule_worked_out_on_every_pair():
    # agree works polygons out only where geometry.jaccard_bound leaves room: it must still be
    # the rule itself, Jaccard > 0.5 and angle < 15 deg, on every pair, also at the threshold
    rng = np.random.default_rng(1)
    crowd = np.column_stack([rng.normal(160, 8, 60), rng.normal(160, 8, 60), rng.uniform(20, 60, 60),
                             rng.uniform(10, 30, 60), rng.normal(0, 12, 60)])
    rule = (jaccard(crowd, crowd) > 0.5) & (angle_difference(crowd[:, None, 4], crowd[None, :, 4]) < 15)
    assert (agree(crowd, crowd) == rule).all() and 0.05 < rule.mean() < 0.5
    # aligned along the opening: 30 x 10 shifted 10 px is 200 / 400 = 0.5 exactly (not over); 9.99 px is
    # over, by 4e-4 (200.1 / 399.9): there the bound equals the index and must not rule the pair out
    base = np.array([100.0, 100, 30, 10, 0])
    pairs = np.array([base + [10, 0, 0, 0, 0], base + [9.99, 0, 0, 0, 0]])
    assert agree(base, pairs).tolist() == [[False, True]]
