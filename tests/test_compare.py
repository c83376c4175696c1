import numpy as np
import pytest

from grasp_viz.compare import Comparison, is_predictions_file, markdown, sign_test
from grasp_viz.metric import overlap

GT = np.array([[100.0, 100, 40, 20, 0]])


def moved(dx=0.0, dtheta=0.0):
    return GT[0] + [dx, 0, 0, 0, dtheta]


@pytest.mark.parametrize("fixed, broken, p", [
    (0, 0, 1.0),  # nothing discordant
    (5, 0, 0.0625),  # 2 * 1 / 2^5
    (0, 5, 0.0625),  # two-sided: symmetric
    (3, 1, 0.625),  # 2 * (1 + 4) / 16
    (6, 2, 0.2890625),  # 2 * (1 + 8 + 28) / 256
    (10, 0, 0.001953125),  # 2 / 1024
    (5000, 5000, 1.0),  # large n: exact integers, no overflow
])
def test_sign_test_by_hand(fixed, broken, p):
    assert sign_test(fixed, broken) == p


def test_sign_test_matches_the_binomial_tail():
    # 60 of 100 discordant pairs one way: 2 * sum_{i<=40} C(100, i) / 2^100 = 0.056888
    # (scipy.stats.binomtest(60, 100).pvalue gives the same).
    assert sign_test(60, 40) == pytest.approx(0.0568879336, rel=1e-9)


# Six images with the one GT; A's and B's top-1 (None: no prediction):
#   a: both exact              -> both right
#   b: A 100 px off, B exact   -> fixed by B
#   c: A exact, B 100 px off   -> broken by B
#   d: A none, B 100 px off    -> both wrong
#   e: A shifted 20 px (Jaccard 1/3), B exact -> both right at 25 %, fixed at 35 %
#   f: A turned 22 deg, B exact               -> both right at 30 deg, fixed at 20 deg
IDS = list("abcdef")
A = [moved(), moved(100), moved(), None, moved(20), moved(0, 22)]
B = [moved(), moved(), moved(100), moved(100), moved(), moved()]


def comparison():
    def overlaps(top1):
        return [overlap(np.zeros((0, 5)) if t is None else t, GT) for t in top1]
    return Comparison(IDS, overlaps(A), overlaps(B))


def test_fixed_broken_both_wrong_at_the_metric_thresholds():
    c = comparison()
    assert c.fixed() == ["b"] and c.broken() == ["c"] and c.both_wrong() == ["d"]
    assert c.both_right() == ["a", "e", "f"]
    assert c.fixed(0.35) == ["b", "e"] and c.fixed(angle_threshold=20) == ["b", "f"]


def test_tables_of_both_with_the_paired_difference():
    tables = comparison().tables()
    # Jaccard 25 %: A right on a c e f, B on a b e f: 4/6 each, 1 fixed, 1 broken, p = 1.
    cell = tables["jaccard"][0.25]
    assert (cell.a, cell.b, cell.difference, cell.fixed, cell.broken, cell.p_value) == (4 / 6, 4 / 6, 0.0, 1, 1, 1.0)
    # Jaccard 35 %: A loses e; B gains: 3/6 vs 4/6, fixed b e, broken c: p = 2 * 4 / 8 = 1.
    cell = tables["jaccard"][0.35]
    assert (cell.a, cell.b, cell.fixed, cell.broken) == (3 / 6, 4 / 6, 2, 1)
    assert cell.difference == pytest.approx(1 / 6)
    # 20 deg: A loses f (22 deg off).
    cell = tables["angle"][20.0]
    assert (cell.a, cell.b, cell.fixed, cell.broken) == (3 / 6, 4 / 6, 2, 1)
    assert list(tables["jaccard"]) == [0.20, 0.25, 0.30, 0.35]
    assert list(tables["angle"]) == [30.0, 25.0, 20.0, 15.0, 10.0]


def test_report_and_json_name_both_models_and_the_lists():
    c = comparison()
    text = c.report("old.pt", "new.json")
    assert "A: old.pt   B: new.json   paired on 6 images" in text
    assert "A 66.67 %   B 66.67 %   B - A +0.00 points   (fixed 1, broken 1, sign test p = 1)" in text
    assert "fixed by B (1): b" in text and "broken by B (1): c" in text and "both wrong (1): d" in text
    data = c.to_json("old.pt", "new.json")
    assert data["table_i_jaccard_at_30deg"]["0.35"]["fixed"] == 2
    assert data["fixed_by_b"] == ["b"] and data["accuracy"]["p_value"] == 1.0


def test_mismatched_lengths_are_refused():
    with pytest.raises(ValueError, match="3 images, 2 results of A and 3 of B"):
        Comparison(["a", "b", "c"], [overlap(GT[0], GT)] * 2, [overlap(GT[0], GT)] * 3)


def test_what_compare_names():
    assert is_predictions_file("runs/other.JSON") and not is_predictions_file("runs/best.pt")


def test_panel_markdown_gives_each_cell_at_the_tabs_thresholds():
    text = markdown(comparison(), "shipped", "v1", jaccard_threshold=0.35)
    lines = text.splitlines()
    assert lines[0] == "**A** shipped · **B** v1, paired on 6 images"
    # at Jaccard 35 % A is right on a c f, B on a b e f: fixed b e, broken c
    assert "A **50.0 %**, B **66.7 %** (+16.7 points; fixed by B 2, broken 1; sign test p = 1)" in lines[1]
    assert "| Jaccard > 35 % | 50.0 | 66.7 | +16.7 | 2 / 1 | 1 |" in lines
    assert "| Table II (Jaccard > 0.35) | A % | B % | B − A | fixed / broken | p |" in lines
    assert "| angle < 20° | 33.3 | 66.7 | +33.3 | 3 / 1 | 0.625 |" in lines  # A also loses f: 22 deg off
    assert "no labelled image" in markdown(Comparison([], [], []), "a", "b")
