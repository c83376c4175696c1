import math

import numpy as np
import torch

from grasp_viz.anchors import AnchorConfig
from grasp_viz.geometry import angle_difference
from grasp_viz.matching import UNMATCHED, assign, match, match_iou

CONFIG = AnchorConfig()
GRID = (10, 10)


def anchor_index(row, col, angle):
    return (row * 10 + col) * 6 + CONFIG.angles.index(angle)


def positives(matches):
    return {a: g for a, g in enumerate(matches.tolist()) if g != UNMATCHED}


def test_gt_at_a_cell_centre_with_20_degrees_matches_exactly_the_15_degree_anchor():
    m = match(torch.tensor([[48.0 + 32 * 3, 16.0 + 32 * 5, 40, 20, 20]]), GRID, CONFIG)
    assert positives(m) == {anchor_index(5, 4, 15): 0}


def test_minus_89_matches_minus_75():
    m = match(torch.tensor([[100.0, 100, 40, 20, -89]]), GRID, CONFIG)
    assert positives(m) == {anchor_index(3, 3, -75): 0}


def test_plus_89_matches_plus_75_and_minus_90_matches_one_end_bin():
    m = match(torch.tensor([[100.0, 100, 40, 20, 89], [200.0, 200, 40, 20, -90]]), GRID, CONFIG)
    # -90 is 15 deg from both 75 and -75: the earlier anchor in the order (75) takes it.
    assert positives(m) == {anchor_index(3, 3, 75): 0, anchor_index(6, 6, 75): 1}


def test_bin_border_goes_to_the_earlier_anchor():
    m = match(torch.tensor([[100.0, 100, 40, 20, 0], [100.0, 200, 40, 20, 30]]), GRID, CONFIG)
    assert positives(m) == {anchor_index(3, 3, 15): 0, anchor_index(6, 3, 45): 1}


def test_centre_on_a_cell_border_goes_left_and_up():
    # x = 64 is the border of columns 1 and 2; y = 96 of rows 2 and 3 -> (row 2, col 1).
    m = match(torch.tensor([[64.0, 96, 40, 20, 45]]), GRID, CONFIG)
    assert positives(m) == {anchor_index(2, 1, 45): 0}


def test_several_gts_on_one_anchor_take_the_nearest_centre_never_an_average():
    cell = (3, 3)  # anchor centre (112, 112)
    gts = torch.tensor([[100.0, 100, 40, 20, 10], [110.0, 113, 60, 20, 20], [120.0, 125, 40, 20, 14]])
    m = match(gts, GRID, CONFIG)
    assert positives(m) == {anchor_index(*cell, 15): 1}
    # ties: the lower GT index wins, whatever the input order
    tie = torch.tensor([[110.0, 112, 40, 20, 10], [114.0, 112, 40, 20, 20]])
    assert positives(match(tie, GRID, CONFIG)) == {anchor_index(*cell, 15): 0}
    assert positives(match(tie.flip(0), GRID, CONFIG)) == {anchor_index(*cell, 15): 0}


def test_gt_outside_the_grid_is_unmatched_and_empty_input_works():
    gts = torch.tensor([[-5.0, 100, 40, 20, 0], [100.0, 400, 40, 20, 0]])
    assert assign(gts, GRID, CONFIG).tolist() == [UNMATCHED, UNMATCHED]
    assert (match(gts, GRID, CONFIG) == UNMATCHED).all()
    assert (match(torch.zeros((0, 5)), GRID, CONFIG) == UNMATCHED).all()


def brute_force_match(gts, config, grid):
    """An independent reading of the rule, one anchor and one GT at a time."""
    anchors = config.anchors(grid).tolist()
    out = []
    for a in anchors:
        best, best_d = UNMATCHED, math.inf
        for i, g in enumerate(gts.tolist()):
            col = max(math.ceil(g[0] / config.stride) - 1, 0)
            row = max(math.ceil(g[1] / config.stride) - 1, 0)
            if not (0 <= g[0] and 0 <= g[1] and col < grid[1] and row < grid[0]):
                continue
            if abs(a[0] - (col + 0.5) * config.stride) > 1e-6 or abs(a[1] - (row + 0.5) * config.stride) > 1e-6:
                continue
            diffs = [float(angle_difference(g[4], t)) for t in config.angles]
            if config.angles[diffs.index(min(diffs))] != a[4]:
                continue
            d = (g[0] - a[0]) ** 2 + (g[1] - a[1]) ** 2
            if d < best_d:
                best, best_d = i, d
        out.append(best)
    return out


def test_vectorised_match_equals_brute_force_on_random_gts():
    rng = np.random.default_rng(0)
    for k in (4, 6):
        config = AnchorConfig(angles=tuple(90 - 180 / k * (i + 0.5) for i in range(k)))
        gts = torch.tensor(np.stack([
            rng.uniform(-10, 330, 60), rng.uniform(-10, 330, 60),
            rng.uniform(20, 80, 60), rng.uniform(10, 30, 60),
            rng.choice([-90, -60, -30, 0, 30, 60, 89.5, -89.5, 12.3], 60),
        ], -1), dtype=torch.float32)
        assert match(gts, GRID, config).tolist() == brute_force_match(gts, config, GRID)


def test_every_positive_satisfies_the_papers_rule():
    rng = np.random.default_rng(1)
    gts = torch.tensor(np.stack([rng.uniform(0, 320, 40), rng.uniform(0, 320, 40), rng.uniform(20, 80, 40),
                                 rng.uniform(10, 30, 40), rng.uniform(-90, 90, 40)], -1), dtype=torch.float32)
    anchors = CONFIG.anchors(GRID)
    m = match(gts, GRID, CONFIG)
    pos = torch.nonzero(m != UNMATCHED).squeeze(1)
    g = gts[m[pos]]
    assert ((g[:, :2] - anchors[pos, :2]).abs() <= 16 + 1e-4).all()
    assert (angle_difference(g[:, 4], anchors[pos, 4]) <= 15 + 1e-4).all()


def test_iou_matching_by_hand():
    anchors = torch.tensor([[0.0, 0, 54, 54, 0], [100.0, 0, 54, 54, 0], [0.0, 0, 54, 54, 45]])
    gts = torch.tensor([[0.0, 0, 54, 27, 0]])  # half of the first anchor: IoU 0.5 exactly
    assert match_iou(gts, anchors).tolist() == [0, UNMATCHED, UNMATCHED]
    assert match_iou(torch.zeros((0, 5)), anchors).tolist() == [UNMATCHED] * 3


def test_positives_on_real_cornell_centre_crops_equal_the_brute_force_count(cornell_root):
    from grasp_viz.augment import center_crop
    from grasp_viz.cornell import open_cornell

    data = open_cornell(cornell_root)
    total, gts = 0, 0
    for sample in list(data)[::4]:  # 25 images keep the brute force quick
        _, crop_gts, _, _ = center_crop(data.load_image(sample.id), sample.pos)
        g = torch.tensor(crop_gts, dtype=torch.float32)
        m = match(g, GRID, CONFIG)
        assert m.tolist() == brute_force_match(g, CONFIG, GRID)
        total += int((m != UNMATCHED).sum())
        gts += len(g)
    # Several labels of one grasp region share a cell and an angle bin, so fewer anchors
    # are positive than there are GTs (389 for all 473 GTs of the 100 images, see bench).
    assert 0.6 * gts < total < gts


def test_positives_on_the_augmented_cornell_crops(crops_root):
    from grasp_viz.augment import center_crop
    from grasp_viz.cornell import load_image
    from grasp_viz.crops import SCALE, open_crops

    for crop in open_crops(crops_root)[:40]:
        _, g, _, _ = center_crop(load_image(crop.image_path), crop.grasps, scale=1 / SCALE)
        g = torch.tensor(g, dtype=torch.float32)
        assert match(g, GRID, CONFIG).tolist() == brute_force_match(g, CONFIG, GRID)


def test_a_gt_near_a_bin_border_also_matches_the_anchor_across_it():
    # 2 deg is 2 deg from the 0 deg border of the 15 and -15 bins (own bin: 15, 13 deg away);
    # 22 deg is 8 deg from the 30 deg border (own: 15); -88 is 2 deg from the -90 border
    # (own: -75; across it: 75, which wraps).
    gts = torch.tensor([[100.0, 100, 40, 20, 2], [200.0, 100, 40, 20, 22], [100.0, 200, 40, 20, -88]])
    assert positives(match(gts, GRID, CONFIG)) == {
        anchor_index(3, 3, 15): 0, anchor_index(3, 6, 15): 1, anchor_index(6, 3, -75): 2}
    assert positives(match(gts, GRID, CONFIG, near=5)) == {
        anchor_index(3, 3, 15): 0, anchor_index(3, 3, -15): 0,
        anchor_index(3, 6, 15): 1,  # 8 deg from its border: not within 5
        anchor_index(6, 3, -75): 2, anchor_index(6, 3, 75): 2}
    assert positives(match(gts, GRID, CONFIG, near=10))[anchor_index(3, 6, 45)] == 1


def test_a_gt_exactly_on_a_border_gets_both_anchors_and_own_bins_win_over_second_matches():
    on = torch.tensor([[100.0, 100, 40, 20, 0]])  # own: 15 (the earlier anchor), across: -15
    assert positives(match(on, GRID, CONFIG, near=1)) == {anchor_index(3, 3, 15): 0, anchor_index(3, 3, -15): 0}
    # GT 0 (-14 deg: own bin -15) is farther from the cell centre (112, 112) than GT 1 (1 deg,
    # own bin 15, whose second match is -15); the -15 anchor still goes to GT 0, its own.
    gts = torch.tensor([[100.0, 100, 40, 20, -14], [111.0, 111, 40, 20, 1]])
    assert positives(match(gts, GRID, CONFIG, near=5)) == {anchor_index(3, 3, -15): 0, anchor_index(3, 3, 15): 1}
    assert positives(match(gts[1:], GRID, CONFIG, near=5)) == {anchor_index(3, 3, 15): 0, anchor_index(3, 3, -15): 0}


def test_a_centre_near_a_cell_border_also_matches_the_neighbour_cells_anchor_of_its_bin():
    # Cell (row 3, col 3) covers x, y in (96, 128]. (99, 112): 3 px from its left border -> also
    # col 2; (126, 126): 2 px from the right and bottom borders -> also col 4, row 4 and the
    # corner (4, 4); (112, 112) is 16 px from every border; (2, 100) is in col 0: no col -1.
    gts = torch.tensor([[99.0, 112, 40, 20, 20], [126.0, 126, 40, 20, -50],
                        [112.0, 240, 40, 20, 80], [2.0, 100, 40, 20, 10]])
    assert positives(match(gts, GRID, CONFIG)) == {
        anchor_index(3, 3, 15): 0, anchor_index(3, 3, -45): 1, anchor_index(7, 3, 75): 2, anchor_index(3, 0, 15): 3}
    assert positives(match(gts, GRID, CONFIG, near_px=4)) == {
        anchor_index(3, 3, 15): 0, anchor_index(3, 2, 15): 0,
        anchor_index(3, 3, -45): 1, anchor_index(3, 4, -45): 1, anchor_index(4, 3, -45): 1, anchor_index(4, 4, -45): 1,
        anchor_index(7, 3, 75): 2,
        anchor_index(3, 0, 15): 3}
    # 3 px is not within 2: GT 0 keeps one anchor; GT 1 (2 px) too, as "within" is strict
    assert positives(match(gts, GRID, CONFIG, near_px=2)) == positives(match(gts, GRID, CONFIG))


def test_a_neighbour_cells_own_gt_wins_over_a_second_match_from_across_the_border():
    # GT 0 sits in col 2, 1 px from its right border, 17 px from col 3's centre (112, 112);
    # GT 1 is col 3's own (x = 128 is col 3 by the ceil rule), 17.9 px from it: own wins.
    gts = torch.tensor([[95.0, 112, 40, 20, 20], [128.0, 120, 40, 20, 20]])
    m = positives(match(gts, GRID, CONFIG, near_px=4))
    assert m[anchor_index(3, 2, 15)] == 0 and m[anchor_index(3, 3, 15)] == 1
    assert m[anchor_index(3, 4, 15)] == 1  # GT 1 is also on col 3's right border
    assert len(m) == 3
