import math

import numpy as np
import pytest
import torch

from grasp_viz.anchors import AnchorConfig
from grasp_viz.loss import hard_negatives
from grasp_viz.matching import UNMATCHED, match
from grasp_viz.teach import WALKTHROUGH, decode_steps, explain_gt, iou_vs_paper, matching_stats, mined_negatives

CONFIG = AnchorConfig()


def test_explain_gt_by_hand():
    # (100, 200): column ceil(100 / 32) = 4, row ceil(200 / 32) = 7 -> cell 6 * 10 + 3 = 63,
    # whose anchors sit at (112, 208); 20 deg is 5 from the 15 deg anchor (index 2).
    e = explain_gt(np.array([100.0, 200, 40, 20, 20]), (10, 10), CONFIG)
    assert (e.column, e.row, e.cell, e.anchor) == (4, 7, 63, 63 * 6 + 2)
    assert e.anchors[:, :2].tolist() == [[112, 208]] * 6
    assert e.angle_differences.tolist() == pytest.approx([55, 25, 5, 35, 65, 85])
    expected = [(100 - 112) / 54, (200 - 208) / 54, math.log(40 / 54), math.log(20 / 54), 5 / 30]
    assert e.offsets.tolist() == pytest.approx(expected, abs=1e-6)
    assert "ceil(100.0 / 32) = 4" in e.text and "tx = (100.0 − 112.0) / 54 = -0.222" in e.text
    # the same anchor as the library's matcher gives
    assert match(torch.tensor([[100.0, 200, 40, 20, 20]]), (10, 10), CONFIG).tolist().index(0) == e.anchor


def test_explain_gt_outside_the_grid():
    e = explain_gt(np.array([-5.0, 10, 40, 20, 0]), (10, 10), CONFIG)
    assert e.anchor == UNMATCHED and "outside the grid" in e.text


def test_decode_steps_invert_the_offsets_of_explain_gt():
    e = explain_gt(np.array([100.0, 200, 40, 20, 20]), (10, 10), CONFIG)
    g, text = decode_steps(e.anchors[2], e.offsets, 6)
    assert g.tolist() == pytest.approx([100, 200, 40, 20, 20], abs=1e-6)
    assert "x = 112.0 + -0.222 · 54 = 100.0" in text


def test_matching_stats_for_k_and_size():
    gts = np.array([[100.0, 200, 40, 20, 20], [102.0, 202, 40, 20, 22], [250.0, 50, 30, 15, -80]])
    stats, m, config = matching_stats(gts, (10, 10), 54, 6, 32)
    # the first two GTs share a cell and a bin: 2 positives, 598 negatives
    assert (stats.positives, stats.anchors, stats.hard_negatives) == (2, 600, 6)
    assert stats.ratio == pytest.approx(299)
    stats4, _, config4 = matching_stats(gts, (10, 10), 40, 4, 32)
    assert stats4.anchors == 400 and config4.size == 40 and config4.k == 4
    # a stride-16 model's 20 x 20 grid, cells of 16 px: the first two GTs still share one (column
    # ceil(100 / 16) = ceil(102 / 16) = 7, row ceil(200 / 16) = ceil(202 / 16) = 13, 0-based cell
    # 12 * 20 + 6) and a bin; the third is in row ceil(50 / 16) = 4, column ceil(250 / 16) = 16
    stats16, m16, config16 = matching_stats(gts, (20, 20), 54, 6, stride=16)
    assert config16.stride == 16 and (stats16.positives, stats16.anchors) == (2, 2400)
    assert sorted(np.nonzero(m16 != UNMATCHED)[0] // 6) == [3 * 20 + 15, 12 * 20 + 6]


def test_mined_negatives_are_the_losses():
    rng = np.random.default_rng(0)
    scores = rng.uniform(size=600)
    matches = np.full(600, UNMATCHED)
    matches[[5, 17]] = 0
    mined = mined_negatives(scores, matches)
    expected = hard_negatives(torch.tensor(scores)[None], torch.tensor(matches != UNMATCHED)[None])[0]
    assert sorted(mined.tolist()) == torch.nonzero(expected).squeeze(1).tolist() and len(mined) == 6
    assert (np.diff(scores[mined]) <= 0).all()


def test_iou_matching_misses_a_thin_turned_grasp_that_the_paper_matches():
    gts = np.array([[112.0, 208, 40, 10, 45], [48.0, 48, 54, 54, 0]])
    paper, iou, _ = iou_vs_paper(gts, (10, 10), CONFIG)
    assert paper.tolist() == [True, True] and iou.tolist() == [False, True]


def test_walkthrough_cites_the_equations():
    text = " ".join(page.text for page in WALKTHROUGH)
    for ref in ("eq. (2)", "Eqs. (3)-(5)", "Sec. IV-C", "Sec. IV-B"):
        assert ref in text


def test_page_7_says_why_the_paper_rule_gives_a_gt_no_positive():
    from grasp_viz.teach import iou_text

    paper, iou = np.array([True, False, False]), np.array([True, False, False])
    text = iou_text(paper, iou, outside=np.array([False, True, False]), size=54)
    assert text.startswith("**IoU ≥ 0.5 with horizontal 54 px anchors** gives a positive to 1 of 3 GTs (GT 0); "
                           "the paper's rule to 1 (GT 0).")
    assert "GT 1: centre outside the network input, so the paper's rule has no cell for it." in text
    assert "GT 2: its anchor went to a nearer GT." in text
    inside = iou_text(np.array([True, True]), np.array([False, True]), np.array([False, False]), 54)
    assert "outside" not in inside and "nearer" not in inside


def test_each_walkthrough_page_names_overlays_that_exist():
    from grasp_viz.app.teach import TEACH

    assert all(page.layers and set(page.layers) <= set(TEACH) for page in WALKTHROUGH)
    assert WALKTHROUGH[6].layers == ("gt", "iou") and "centre is inside" in WALKTHROUGH[6].text
