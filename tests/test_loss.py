import math

import pytest
import torch
import torch.nn.functional as F

from grasp_viz.anchors import AnchorConfig
from grasp_viz.coder import decode, encode
from grasp_viz.loss import ALPHA, fcgn_loss, hard_negatives, nearby_targets, targets
from grasp_viz.matching import UNMATCHED

CONFIG = AnchorConfig()


def test_hard_negatives_by_hand():
    score = torch.tensor([[0.9, 0.1, 0.8, 0.7, 0.2, 0.3], [0.5, 0.4, 0.3, 0.2, 0.1, 0.0]])
    positive = torch.tensor([[True, False, False, False, False, False], [False] * 6])
    # image 0: 1 positive -> the 3 highest-scoring non-positives: 0.8, 0.7, 0.3 (not the
    # positive's own 0.9); image 1: no positive -> no negative.
    assert hard_negatives(score, positive).tolist() == [
        [False, False, True, True, False, True], [False] * 6]


def test_hard_negatives_are_capped_by_what_is_there():
    positive = torch.tensor([[True, True, False]])
    assert hard_negatives(torch.rand(1, 3), positive).tolist() == [[False, False, True]]


def test_targets_encode_the_matched_gt():
    gts = [torch.tensor([[100.0, 100, 40, 20, 20]]), torch.zeros((0, 5))]
    matches, deltas = targets(gts, (10, 10), CONFIG)
    assert matches.shape == (2, 600) and deltas.shape == (2, 600, 5)
    pos = torch.nonzero(matches[0] != UNMATCHED).squeeze(1)
    assert pos.tolist() == [(3 * 10 + 3) * 6 + 2]
    back = decode(CONFIG.anchors((10, 10))[pos], deltas[0, pos], CONFIG.k)
    assert back[0].tolist() == pytest.approx([100, 100, 40, 20, 20], abs=1e-4)
    assert (matches[1] == UNMATCHED).all() and (deltas[1] == 0).all()


def test_loss_by_hand_on_a_tiny_batch():
    # 1 image, 8 anchors, anchor 0 positive; zero logits -> CE = log 2 for every kept anchor:
    # 1 positive + 3 hard negatives -> cls = 4 log 2 / 1; regression off by 0.5 in tx only:
    # smooth-L1(0.5) = 0.5 * 0.5^2 = 0.125 -> loss = 4 log 2 + 10 * 0.125.
    logits = torch.zeros(1, 8, 2)
    deltas = torch.zeros(1, 8, 5)
    target = torch.zeros(1, 8, 5)
    target[0, 0, 0] = 0.5
    matches = torch.full((1, 8), UNMATCHED)
    matches[0, 0] = 0
    out = fcgn_loss({"logits": logits, "deltas": deltas}, matches, target)
    assert out["cls"].item() == pytest.approx(4 * math.log(2))
    assert out["reg"].item() == pytest.approx(0.125)
    assert out["loss"].item() == pytest.approx(4 * math.log(2) + ALPHA * 0.125)
    assert out["positives"].item() == 1


def test_loss_mines_the_confident_negatives():
    # Negatives 1 and 2 are confidently "graspable" (wrong): they must be the ones mined.
    logits = torch.zeros(1, 6, 2)
    logits[0, 1, 1] = 5.0
    logits[0, 2, 1] = 4.0
    logits[0, 3, 1] = 3.0
    matches = torch.full((1, 6), UNMATCHED)
    matches[0, 0] = 0
    out = fcgn_loss({"logits": logits, "deltas": torch.zeros(1, 6, 5)}, matches, torch.zeros(1, 6, 5))
    ce = lambda l: F.cross_entropy(torch.tensor([[0.0, l]]), torch.tensor([0])).item()
    assert out["cls"].item() == pytest.approx(math.log(2) + ce(5.0) + ce(4.0) + ce(3.0))


def test_no_positive_gives_a_finite_zero_loss_with_gradient_path():
    logits = torch.randn(2, 600, 2, requires_grad=True)
    deltas = torch.randn(2, 600, 5, requires_grad=True)
    out = fcgn_loss({"logits": logits, "deltas": deltas}, torch.full((2, 600), UNMATCHED), torch.zeros(2, 600, 5))
    assert torch.isfinite(out["loss"]) and out["loss"].item() == 0.0
    out["loss"].backward()
    assert logits.grad is not None and torch.isfinite(logits.grad).all()


def test_normalised_by_the_number_of_positives():
    torch.manual_seed(0)
    logits, deltas, target = torch.randn(1, 600, 2), torch.randn(1, 600, 5), torch.randn(1, 600, 5)
    m1 = torch.full((1, 600), UNMATCHED)
    m1[0, :10] = 0
    m2 = torch.cat([m1, m1])  # the same image twice: per-positive loss is unchanged
    one = fcgn_loss({"logits": logits, "deltas": deltas}, m1, target)
    two = fcgn_loss({"logits": logits.repeat(2, 1, 1), "deltas": deltas.repeat(2, 1, 1)}, m2, target.repeat(2, 1, 1))
    assert two["loss"].item() == pytest.approx(one["loss"].item(), rel=1e-5)


def test_a_negative_whose_box_is_right_is_not_mined_and_the_next_hardest_is():
    from grasp_viz.coder import encode
    from grasp_viz.loss import not_wrong

    gt = torch.tensor([[100.0, 100, 40, 20, 15.0]])  # matched by its cell's 15 deg anchor
    matches, deltas = targets([gt], (10, 10), CONFIG)
    positive = matches != UNMATCHED
    anchors = CONFIG.anchors((10, 10))
    (pos,) = torch.nonzero(positive[0]).squeeze(1).tolist()
    twin = pos + 1  # the same cell's next anchor (-15 deg): unmatched, but it can decode onto the GT
    out = {"grid": (10, 10), "deltas": torch.zeros(1, 600, 5), "logits": torch.zeros(1, 600, 2)}
    out["deltas"][0, twin] = encode(anchors[[twin]], gt, CONFIG.k)[0]
    margin = torch.linspace(0, 1, 600)  # scores: the later anchors harder ...
    margin[twin] = 5.0  # ... and the twin the hardest of all
    out["logits"][0, :, 1] = margin
    paper = hard_negatives(out["logits"][..., 1], positive)
    assert paper[0, twin] and paper.sum() == 3
    ignore = not_wrong(out, [gt], CONFIG, torch.ones(1, 600, dtype=torch.bool))
    assert ignore[0, twin] and ignore.sum() <= 2  # the twin; at most the positive itself besides
    mined = hard_negatives(out["logits"][..., 1], positive, ignore=ignore)
    assert not mined[0, twin] and mined.sum() == 3 and mined[0, -1]  # the next hardest fill in
    losses = fcgn_loss(out, matches, deltas, ignore)
    assert losses["ignored"] == ignore.sum() and losses["cls"] < fcgn_loss(out, matches, deltas)["cls"]


def test_rank_loss_by_hand():
    # margins s = logit 1 - logit 0. Image 0: s = (ln 3, 0, 0, 0), anchor 0 positive:
    # logsumexp = ln 6, the positives' = ln 3 -> ln 2. Image 1: s = 0, anchors 1 and 2 positive:
    # ln 4 - ln 2 = ln 2. Image 2 has no positive and is left out of the mean.
    logits = torch.zeros(3, 4, 2, requires_grad=True)
    with torch.no_grad():
        logits[0, 0, 1] = math.log(3)
    matches = torch.full((3, 4), UNMATCHED)
    matches[0, 0], matches[1, 1], matches[1, 2] = 0, 0, 1
    deltas = torch.zeros(3, 4, 5)
    plain = fcgn_loss({"logits": logits, "deltas": deltas}, matches, deltas)
    ranked = fcgn_loss({"logits": logits, "deltas": deltas}, matches, deltas, rank_weight=2.0)
    assert plain["rank"].item() == 0.0 and ranked["cls"].item() == plain["cls"].item()
    assert ranked["rank"].item() == pytest.approx(math.log(2))
    assert ranked["loss"].item() == pytest.approx(plain["loss"].item() + 2 * math.log(2))
    # its gradient raises the positive and lowers the others: d/ds_i = softmax_i - [i positive] * softmax_i / sum_P
    ranked["rank"].backward()
    grad = logits.grad[..., 1]  # = d/ds, since s = logit 1 - logit 0
    assert grad[0].tolist() == pytest.approx([(0.5 - 1) / 2, 1 / 12, 1 / 12, 1 / 12])
    assert grad[1].tolist() == pytest.approx([1 / 8, -1 / 8, -1 / 8, 1 / 8]) and grad[2].abs().sum() == 0


def test_rank_loss_without_positives_is_a_finite_zero():
    logits = torch.randn(2, 600, 2, requires_grad=True)
    out = fcgn_loss({"logits": logits, "deltas": torch.zeros(2, 600, 5)}, torch.full((2, 600), UNMATCHED),
                    torch.zeros(2, 600, 5), rank_weight=1.0)
    assert out["rank"].item() == 0.0 and out["loss"].item() == 0.0
    out["loss"].backward()
    assert torch.isfinite(logits.grad).all()


def test_box_quality_is_each_positives_jaccard_with_its_own_gt():
    from grasp_viz.coder import encode
    from grasp_viz.loss import box_quality

    # Two GTs of one image, in cells (3, 3) and (6, 6). The first positive's box decodes onto its
    # GT exactly (Jaccard 1); the second's is its GT moved by half its width along its own
    # axis (theta 0): intersection w/2 x h, union 3/2 w h, Jaccard 1/3.
    gts = [torch.tensor([[100.0, 100, 40, 20, 15.0], [200.0, 200, 40, 20, 0.0]])]
    matches, _ = targets(gts, (10, 10), CONFIG)
    first, second = torch.nonzero(matches[0] != UNMATCHED).squeeze(1).tolist()
    assert matches[0, first] == 0 and matches[0, second] == 1
    anchors = CONFIG.anchors((10, 10))
    out = {"grid": (10, 10), "deltas": torch.zeros(1, 600, 5)}
    out["deltas"][0, first] = encode(anchors[[first]], gts[0][[0]], CONFIG.k)[0]
    out["deltas"][0, second] = encode(anchors[[second]], torch.tensor([[220.0, 200, 40, 20, 0]]), CONFIG.k)[0]
    q = box_quality(out, gts, matches, CONFIG)
    assert q[0, first].item() == pytest.approx(1.0, abs=1e-4)
    assert q[0, second].item() == pytest.approx(1 / 3, abs=1e-4)
    assert q.count_nonzero() == 2  # 0 at every other anchor


def test_quality_targets_soften_only_the_positives():
    # 1 image, 8 anchors, anchor 0 positive with quality q = 0.25, logit margin m at the
    # positive: its soft CE is -(q log s(m) + (1 - q) log(1 - s(m))); at m = log(q / (1 - q)),
    # where P(graspable) = q, its gradient is 0. Negatives keep target 0.
    q, m = 0.25, math.log(0.25 / 0.75)
    logits = torch.zeros(1, 8, 2)
    logits[0, 0, 1] = m
    logits.requires_grad_(True)
    matches = torch.full((1, 8), UNMATCHED)
    matches[0, 0] = 0
    quality = torch.zeros(1, 8)
    quality[0, 0] = q
    quality[0, 5] = 0.9  # not a positive: ignored
    zeros = torch.zeros(1, 8, 5)
    out = fcgn_loss({"logits": logits, "deltas": zeros}, matches, zeros, quality=quality)
    sigmoid = 1 / (1 + math.exp(-m))
    positive_ce = -(q * math.log(sigmoid) + (1 - q) * math.log(1 - sigmoid))
    assert out["cls"].item() == pytest.approx(positive_ce + 3 * math.log(2))
    out["loss"].backward()
    assert logits.grad[0, 0].abs().max().item() == pytest.approx(0.0, abs=1e-6)
    # quality 1 at the positive is the paper's loss
    ones = torch.ones(1, 8)
    paper = fcgn_loss({"logits": logits.detach(), "deltas": zeros}, matches, zeros)
    assert fcgn_loss({"logits": logits.detach(), "deltas": zeros}, matches, zeros, quality=ones)["cls"].item() == pytest.approx(paper["cls"].item())


def test_normalised_targets_by_hand():
    # The co-author's form: tx off by 0.05 and t_theta by 0.3, divided by 0.1 -> residuals 0.5
    # (quadratic: 0.5 * 0.5^2 = 0.125) and 3 (linear: 3 - 0.5 = 2.5); weight 2 -> 2 * 2.625.
    # The paper's form on the same: 0.5 * (0.05^2 + 0.3^2) = 0.04625, weight 10.
    deltas = torch.zeros(1, 8, 5)
    target = torch.zeros(1, 8, 5)
    target[0, 0, 0], target[0, 0, 4] = 0.05, 0.3
    matches = torch.full((1, 8), UNMATCHED)
    matches[0, 0] = 0
    outputs = {"logits": torch.zeros(1, 8, 2), "deltas": deltas}
    code = fcgn_loss(outputs, matches, target, alpha=2.0, std=(0.1, 0.1, 0.2, 0.2, 0.1))
    paper = fcgn_loss(outputs, matches, target)
    assert code["reg"].item() == pytest.approx(2.625)
    assert code["loss"].item() == pytest.approx(4 * math.log(2) + 2 * 2.625)
    assert paper["reg"].item() == pytest.approx(0.04625)
    assert code["cls"].item() == pytest.approx(paper["cls"].item())


# Three GTs by hand on the 10 x 10 grid: a and c in cell (row 2, col 3), whose anchors sit at
# (112, 80); b below, in row 3 (anchors at (112, 112)). a and b at 15 deg (the 15 deg anchor,
# index 2), c at 50 (the 45 deg anchor, index 1). a's anchor 140 has b 20 px away in its bin;
# b's anchor 200 has a 27 px away; c's anchor 139 has a 5 px away, but 35 deg off its 45.
NEARBY = torch.tensor([[112.0, 85, 40, 20, 15], [112, 100, 40, 20, 15], [112, 75, 40, 20, 50]])


def test_nearby_targets_are_the_gts_of_the_bin_within_the_radius():
    matches, _ = targets([NEARBY], (10, 10), CONFIG)
    assert {int(a): int(matches[0, a]) for a in torch.nonzero(matches[0] != UNMATCHED)} == {140: 0, 200: 1, 139: 2}
    index, deltas = nearby_targets([NEARBY], matches, (10, 10), CONFIG, radius=24.0)
    back = decode(CONFIG.anchors((10, 10))[index], deltas, CONFIG.k)
    pairs = {(int(a), tuple(round(v, 3) for v in g.tolist())) for a, g in zip(index, back)}
    assert pairs == {(140, tuple(NEARBY[0].tolist())), (140, tuple(NEARBY[1].tolist())),
                     (200, tuple(NEARBY[1].tolist())), (139, tuple(NEARBY[2].tolist()))}
    # 30 px takes a into b's anchor (27 px) too; 10 px leaves every anchor its own GT alone.
    index, _ = nearby_targets([NEARBY], matches, (10, 10), CONFIG, radius=30.0)
    assert sorted(index.tolist()) == [139, 140, 140, 200, 200]
    index, _ = nearby_targets([NEARBY], matches, (10, 10), CONFIG, radius=10.0)
    assert sorted(index.tolist()) == [139, 140, 200]
    # A second image offsets the flat index by the anchors of one image.
    matches2, _ = targets([torch.zeros((0, 5)), NEARBY], (10, 10), CONFIG)
    index, _ = nearby_targets([torch.zeros((0, 5)), NEARBY], matches2, (10, 10), CONFIG, radius=24.0)
    assert sorted(index.tolist()) == [600 + 139, 600 + 140, 600 + 140, 600 + 200]


def test_a_positive_regresses_onto_the_nearest_of_its_nearby_targets():
    anchors = CONFIG.anchors((10, 10))
    matches, target = targets([NEARBY], (10, 10), CONFIG)
    nearby = nearby_targets([NEARBY], matches, (10, 10), CONFIG, radius=24.0)
    deltas = torch.zeros(1, 600, 5)
    deltas[0, 140] = encode(anchors[140], NEARBY[1], CONFIG.k)  # anchor 140 predicts b exactly
    deltas.requires_grad_(True)
    outputs = {"logits": torch.zeros(1, 600, 2), "deltas": deltas}
    per = {a: F.smooth_l1_loss(deltas[0, a].detach(), target[0, a], reduction="sum").item() for a in (139, 140, 200)}
    assert per[140] > 0  # against its own match, a, it is off
    paper = fcgn_loss(outputs, matches, target)
    near = fcgn_loss(outputs, matches, target, nearby=nearby)
    assert paper["reg"].item() == pytest.approx((per[139] + per[140] + per[200]) / 3)
    assert near["reg"].item() == pytest.approx((per[139] + per[200]) / 3)  # b costs it nothing
    near["loss"].backward()
    assert deltas.grad[0, 140].abs().max().item() == 0.0  # already on b: nothing pulls it to a
    assert deltas.grad[0, 139].abs().max().item() > 0.0
