import numpy as np
import pytest

from grasp_viz.causes import (ANGLE, CAUSES, MISSING_LABEL, NO_PREDICTION, OFF_OBJECT, SIZE_OFFSET, Cause, cause_counts,
                              failure_cause)
from grasp_viz.metric import overlap

# One 40 x 20 GT at (100, 100), opening along x; its circumscribed radius is 22.36 px.
GT = np.array([[100.0, 100, 40, 20, 0]])


def cause(top1, gts=GT, score=0.5, inside=True, **thresholds):
    return failure_cause(top1, score, inside, gts, overlap(np.zeros((0, 5)) if top1 is None else top1, gts),
                         **thresholds)


def test_a_passing_top1_has_no_cause():
    assert cause(GT[0]) is None


def test_no_prediction_or_none_inside_the_input():
    assert cause(None) == Cause(NO_PREDICTION, None, "no candidate lies inside the network input")
    assert cause(GT[0], inside=False).kind == NO_PREDICTION  # even a perfect grasp, if the paper discards it


def test_angle_when_a_gt_overlaps_enough():
    # 20 x 20 squares turned 45 deg about one centre: the octagon over the union is 1/sqrt(2).
    square = np.array([[0.0, 0, 20, 20, 0]])
    assert cause(np.array([0.0, 0, 20, 20, 45]), square) == Cause(
        ANGLE, 0, "angle: overlaps GT 0 (Jaccard 0.71) but 45° off")
    # With a 46 deg threshold it passes: the cause follows the thresholds given.
    assert cause(np.array([0.0, 0, 20, 20, 45]), square, angle_threshold=46) is None


def test_size_offset_too_small_too_large_shifted():
    # Concentric, same angle: half the sides is a quarter of the area, Jaccard 200 / 800 = 0.25,
    # not above 0.25; twice the sides is 800 / 3200. Shifted 30 px along the opening:
    # intersection 10 x 20 = 200, union 1600 - 200 -> 1/7; moved back onto the GT it is the GT.
    assert cause(np.array([100.0, 100, 20, 10, 0])) == Cause(
        SIZE_OFFSET, 0, "size/offset: too small (0.25× the area of GT 0), Jaccard 0.25")
    assert cause(np.array([100.0, 100, 80, 40, 0])) == Cause(
        SIZE_OFFSET, 0, "size/offset: too large (4.00× the area of GT 0), Jaccard 0.25")
    assert cause(np.array([130.0, 100, 40, 20, 0])) == Cause(
        SIZE_OFFSET, 0, "size/offset: shifted 30 px off GT 0 (0 along its jaw, 30 along its opening), Jaccard 0.14")


def test_shifted_says_how_far_along_the_jaw_and_along_the_opening():
    # 12 px along the opening (x), 16 along the jaw (y): 20 px; overlap 28 x 4 = 112 of a union
    # of 1600 - 112, Jaccard 0.075.
    assert cause(np.array([112.0, 116, 40, 20, 0])).text == (
        "size/offset: shifted 20 px off GT 0 (16 along its jaw, 12 along its opening), Jaccard 0.08")
    # Turned 90 deg the jaw is along x (geometry's v = (1, 0)): the same offsets swap, and the
    # overlap is 8 x 24 = 192 of 1600 - 192, Jaccard 0.136.
    turned = np.array([[100.0, 100, 40, 20, -90]])
    assert cause(np.array([112.0, 116, 40, 20, -90]), turned).text == (
        "size/offset: shifted 20 px off GT 0 (12 along its jaw, 16 along its opening), Jaccard 0.14")


def test_size_offset_names_the_fitting_gt_of_highest_jaccard():
    # All three have the right angle; GT 0 is 200 px away, out of reach; GT 1 (Jaccard 1/7)
    # and GT 2 (Jaccard 0, 40 px away, within reach 44.7) fit: GT 1 is named.
    gts = np.array([[300.0, 100, 40, 20, 0], [130, 100, 40, 20, 0], [100, 140, 40, 20, 0]])
    assert cause(np.array([100.0, 100, 40, 20, 0]), gts).text == (
        "size/offset: shifted 30 px off GT 1 (0 along its jaw, 30 along its opening), Jaccard 0.14")


def test_a_confident_grasp_near_the_labels_is_a_likely_missing_label():
    # Turned 90 deg, 40 px below the GT: no overlap (y 120-160 against 90-110), within reach
    # (40 < 44.7) but at another angle. Confident: a missing label; not: the angle.
    turned = np.array([100.0, 140, 40, 20, 90])
    assert cause(turned, score=0.9) == Cause(
        MISSING_LABEL, 0, "likely missing label: score 0.90, 40 px from GT 0, matching no GT")
    assert cause(turned, score=0.5) == Cause(
        ANGLE, 0, "angle: every GT within reach is at another angle (GT 0: 90° off)")
    assert cause(turned, score=0.5, confident=0.4).kind == MISSING_LABEL


def test_between_two_labels_on_their_jaw_line_is_a_likely_missing_label():
    # Two GTs 40 px apart along their jaw (y, at theta 0); the top-1 halfway overlaps neither
    # (y 110-130 against 90-110 and 130-150) but slid 20 px along the jaw onto either it is that
    # GT: a grasp between two labelled ones on one edge, whatever its score.
    gts = np.array([[100.0, 100, 40, 20, 0], [100, 140, 40, 20, 0]])
    assert cause(np.array([100.0, 120, 40, 20, 0]), gts, score=0.1) == Cause(
        MISSING_LABEL, 0, "likely missing label: between GT 0 and GT 1 on their jaw line (20 and 20 px along it), "
        "matching neither")
    # Past GT 1, both labels on one side: shifted, as before.
    assert cause(np.array([100.0, 160, 40, 20, 0]), gts).text == (
        "size/offset: shifted 20 px off GT 1 (20 along its jaw, 0 along its opening), Jaccard 0.00")
    # 30 px across the line: slid along the jaw it still misses both by 30 px.
    assert cause(np.array([130.0, 120, 40, 20, 0]), gts).kind == SIZE_OFFSET
    # The jaw directions of GTs at -89 and 89 deg point opposite ways, (-1, 0) and (1, 0): the
    # grasps are 2 deg apart, and the top-1 between them along x is between them.
    turned = np.array([[100.0, 100, 40, 20, -89], [140, 100, 40, 20, 89]])
    assert cause(np.array([120.0, 100, 40, 20, 90]), turned).kind == MISSING_LABEL
    # Beyond NEAR_LABELS_PX along the line from a label it is not on the labelled object.
    far = np.array([[100.0, 100, 40, 20, 0], [100, 220, 40, 20, 0]])
    assert cause(np.array([100.0, 160, 40, 20, 0]), far).kind == OFF_OBJECT


def test_off_object_when_no_gt_is_within_reach():
    # 48 px below, 20 x 10: out of reach (22.4 + 11.2 = 33.5 px) but within the 50 px of the
    # labels: confident, a missing label; not confident, off the object. 283 px away: off.
    small = np.array([100.0, 148, 20, 10, 90])
    assert cause(small, score=0.9).kind == MISSING_LABEL
    assert cause(small, score=0.5) == Cause(OFF_OBJECT, 0, "off-object: overlaps no GT (nearest, GT 0, 48 px away)")
    assert cause(np.array([300.0, 300, 40, 20, 0]), score=0.99) == Cause(
        OFF_OBJECT, 0, "off-object: overlaps no GT (nearest, GT 0, 283 px away)")


def test_an_image_without_gts_fails_off_object():
    assert cause(GT[0], np.zeros((0, 5)), score=0.99) == Cause(OFF_OBJECT, None, "off-object: the image has no GT")


def test_angle_comes_before_size_offset():
    # Overlaps GT 0 enough at 45 deg off, and GT 1 has the right angle within reach: the angle.
    gts = np.array([[0.0, 0, 20, 20, 45], [25, 0, 20, 20, 0]])
    assert cause(np.array([0.0, 0, 20, 20, 0]), gts).kind == ANGLE


def test_counts_list_every_cause_in_order():
    causes = [None, Cause(ANGLE, 0, ""), Cause(ANGLE, 1, ""), Cause(NO_PREDICTION, None, "")]
    counts = cause_counts(causes)
    assert list(counts) == list(CAUSES)
    assert counts == {ANGLE: 2, SIZE_OFFSET: 0, OFF_OBJECT: 0, MISSING_LABEL: 0, NO_PREDICTION: 1}


@pytest.mark.parametrize("dx", [0.0, 5.0, 30.0, 60.0, 200.0])
def test_every_failure_has_exactly_one_known_cause(dx):
    for theta in (0.0, 20.0, 45.0, 90.0):
        for score in (0.1, 0.95):
            c = cause(np.array([100.0 + dx, 100, 40, 20, theta]), score=score)
            assert c is None or c.kind in CAUSES
