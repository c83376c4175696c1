import numpy as np
import pytest

from grasp_viz.causes import ANGLE, NO_PREDICTION, OFF_OBJECT
from grasp_viz.gallery import (BACKGROUND, COLUMNS, GAP, ROWS, TILE, mosaic, page_count, sort_ids, thumbnail,
                               tile_at)
from grasp_viz.metric import overlap
from grasp_viz.session import Result
from grasp_viz.view import STYLES

GT = np.array([[320.0, 240.0, 120.0, 60.0, 0.0]])


def result(top1, score):
    top1 = None if top1 is None else np.asarray(top1, float)
    return Result(top1, score, top1 is not None, GT, overlap(np.zeros((0, 5)) if top1 is None else top1, GT))


def test_tiles_are_found_from_the_pixel_a_click_lands_on():
    th, tw = TILE
    assert tile_at((GAP, GAP), 12) == 0  # the first pixel of the first tile
    assert tile_at((GAP - 1, GAP), 12) is None  # the gap before it
    assert tile_at((GAP - 0.4, GAP), 12) == 0  # pixel GAP covers [GAP - 0.5, GAP + 0.5)
    assert tile_at((GAP - 0.6, GAP), 12) is None
    assert tile_at((GAP + tw - 1, GAP + th - 1), 12) == 0  # its last pixel
    assert tile_at((GAP + tw, GAP), 12) is None  # the gap after it
    assert tile_at((GAP + tw + GAP, GAP), 12) == 1
    x, y = GAP + 3 * (tw + GAP) + 5, GAP + 2 * (th + GAP) + 5  # column 3, row 2: the 12th
    assert tile_at((x, y), 12) == 11 and tile_at((x, y), 11) is None  # past the last tile of a short page
    assert tile_at((GAP + 4 * (tw + GAP) + 5, GAP), 12) is None  # right of the page
    assert page_count(0) == 1 and page_count(12) == 1 and page_count(13) == 2


def test_mosaic_puts_each_tile_where_tile_at_finds_it():
    tiles = [np.full((*TILE, 3), 10 * i, np.uint8) for i in range(1, 6)]
    page = mosaic(tiles)
    th, tw = TILE
    assert page.shape == (ROWS * (th + GAP) + GAP, COLUMNS * (tw + GAP) + GAP, 3)
    for y in range(0, page.shape[0], 7):
        for x in range(0, page.shape[1], 7):
            i = tile_at((x, y), len(tiles))
            assert page[y, x, 0] == (10 * (i + 1) if i is not None else BACKGROUND[0])
    with pytest.raises(ValueError, match="13 tiles"):
        mosaic([tiles[0]] * 13)


def test_thumbnail_draws_gts_and_the_top1_in_browses_colours_at_a_quarter_scale():
    image = np.full((480, 640, 3), 255, np.uint8)
    right = thumbnail(image, GT, GT[0], correct=True)
    wrong = thumbnail(image, None, GT[0], correct=False, caption="pcd0150")
    assert right.shape == wrong.shape == (*TILE, 3)
    ok, bad, green = STYLES["top1_ok"][1], STYLES["top1_wrong"][1], STYLES["gt_pos"][1]
    # the 120 x 60 rectangle at (320, 240) is 30 x 15 px at (79.875, 59.875): its long edges at y = 52.4, 67.4
    assert tuple(right[52, 80]) == ok and tuple(wrong[67, 80]) == bad
    assert tuple(right[60, 80]) == (255, 255, 255)  # inside the rectangle: the image
    assert (wrong == green).all(axis=2).sum() == 0 and tuple(wrong[TILE[0] - 1, 0]) == BACKGROUND  # caption band
    # a 480 x 640 image fills the tile; a tall one is fitted with bands beside it
    tall = thumbnail(np.full((640, 100, 3), 255, np.uint8), None, None, True)
    assert tuple(tall[60, 0]) == BACKGROUND and tuple(tall[60, 80]) == (255, 255, 255)


def test_sorting_puts_the_hardest_first_and_keeps_ties_in_dataset_order():
    results = {
        "a": result([320, 240, 120, 60, 0], 0.9),  # passes, Jaccard 1
        "b": result([320, 240, 120, 60, 60], 0.4),  # angle: on the GT, 60 deg off
        "c": result([60, 60, 60, 20, 0], 0.5),  # off-object
        "d": result(None, float("nan")),  # no prediction
    }
    ids = ["a", "b", "c", "d", "e"]  # e: not scored yet
    assert sort_ids(ids, results, "id") == ids
    assert sort_ids(ids, results, "score (lowest first)") == ["d", "b", "c", "a", "e"]
    assert sort_ids(ids, results, "best Jaccard (lowest first)")[:2] == ["c", "d"]  # 0, 0: dataset order
    assert sort_ids(ids, results, "best Jaccard (lowest first)")[-2:] == ["a", "e"]
    assert [results[i].cause().kind for i in "bcd"] == [ANGLE, OFF_OBJECT, NO_PREDICTION]
    assert sort_ids(ids, results, "cause") == ["b", "c", "d", "a", "e"]
    with pytest.raises(ValueError, match="sort key"):
        sort_ids(ids, results, "colour")
