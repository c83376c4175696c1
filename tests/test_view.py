import numpy as np
import pytest
import torch

from grasp_viz.anchors import AnchorConfig
from grasp_viz.app.scene import ray_to_pixel, rectangle_segments
from grasp_viz.detector import Detector
from grasp_viz.geometry import jaccard
from grasp_viz.matching import UNMATCHED
from grasp_viz.network import FCGN
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.session import Session, open_entries, score
from grasp_viz.causes import CAUSES
from grasp_viz.compare import Comparison
from grasp_viz.metric import overlap
from grasp_viz.view import (CAUSE_FILTERS, View, cell_of_point, dataset_summary, details, filtered_ids, hits, image_summary,
                            next_hit, parse_id, shown_predictions, top1_correct)


@pytest.fixture(scope="module")
def session():
    torch.manual_seed(0)
    return Session(open_entries(DEMO_ROOT), Detector(FCGN().eval(), AnchorConfig(), {}))


def test_shown_predictions_respect_threshold_top_k_and_order(session):
    s = session.scored("pcd0000")
    scores = s.prediction.scores
    view = View(score_threshold=float(np.median(scores)), top_k=2000)
    shown = shown_predictions(s, view)
    assert (scores[shown] >= view.score_threshold).all()
    assert len(shown) == (scores >= view.score_threshold).sum()
    inside = s.prediction.inside[shown]
    assert (np.diff(inside.astype(int)) <= 0).all()  # inside candidates first
    view.top_k = 5
    assert shown_predictions(s, view).tolist() == shown[:5].tolist()


def test_scored_matches_the_library_matching(session):
    entry = session.entries[0]
    s = session.scored(entry.id)
    positive = np.nonzero(s.matches != UNMATCHED)[0]
    assert len(positive) > 0 and set(s.matches[positive]) <= set(range(len(entry.pos)))
    # each matched anchor's image-pixel centre is within half a cell of its GT's centre
    d = np.abs(s.prediction.anchors[positive, :2] - entry.pos[s.matches[positive], :2])
    assert (d <= 16 + 1e-6).all()


def test_hits_put_the_smallest_containing_rectangle_first():
    big = np.array([[100.0, 100, 80, 40, 0]])
    small = np.array([[100.0, 100, 20, 10, 30], [300.0, 300, 20, 10, 0]])
    layers = {"gt_pos": (big, np.array([0])), "pred": (small, np.array([17, 42]))}
    assert hits((101, 100), layers) == [("pred", 17), ("gt_pos", 0)]
    assert hits((130, 110), layers) == [("gt_pos", 0)]
    assert hits((300, 300), layers) == [("pred", 42)]
    assert hits((500, 10), layers) == []


def test_cell_of_point_uses_the_crop_and_the_ceil_rule():
    matrix = np.array([[1.0, 0, -160], [0, 1.0, -80]])  # the centre crop of 640 x 480
    assert cell_of_point((160 + 32, 80 + 33), (10, 10), matrix, 32) == 1 * 10 + 0
    assert cell_of_point((160 + 320, 80 + 320), (10, 10), matrix, 32) == 99
    assert cell_of_point((100, 100), (10, 10), matrix, 32) is None


def test_ray_to_pixel_and_segments():
    # a ray from (100, 50, -10) straight down the +z axis meets z = 0 at (100, 50)
    assert ray_to_pixel((100.0, 50, -10), (0, 0, 1.0)).tolist() == [100, 50]
    assert ray_to_pixel((0.0, 0, -10), (1.0, 0, 0)) is None
    seg = rectangle_segments(np.array([[10.0, 20, 4, 2, 0]]))
    assert seg.shape == (4, 2, 3)
    assert seg[0, :, :2].tolist() == [[8, 19], [12, 19]]  # p0 -> p1, the opening edge
    assert (seg[1:, 0] == seg[:-1, 1]).all()  # a closed loop


def test_filters_and_summaries(session):
    for entry in session.entries[:6]:
        session.scored(entry.id)
    scored = {e.id: session.cached(e.id) for e in session.entries[:6]}
    results = session.results()
    assert list(results) == list(scored)
    view = View(filter="failures")
    failures = filtered_ids(session.entries, results, view)
    view.filter = "successes"
    successes = filtered_ids(session.entries, results, view)
    assert sorted(failures + successes) == sorted(scored)
    assert all(top1_correct(scored[i], view) for i in successes) and failures
    assert not any(top1_correct(scored[i], view) for i in failures)
    # the failures by cause split the failures, each named by its own rule
    by_cause = []
    for name in CAUSE_FILTERS:
        view.filter = name
        ids = filtered_ids(session.entries, results, view)
        assert all(results[i].cause().kind == name.removeprefix("failures: ") for i in ids)
        by_cause += ids
    assert sorted(by_cause) == sorted(failures)
    text, plots = dataset_summary(session.entries, results, View())
    assert "6 of 30 images scored" in text
    counts = {kind: sum(results[i].cause().kind == kind for i in failures) for kind in CAUSES}
    assert "- failures by cause: " + ", ".join(f"{k} {n}" for k, n in counts.items()) in text
    failed = failures[0]
    summary = image_summary(scored[failed], session.entry(failed), View())
    assert f"- why: {results[failed].cause().text}" in summary
    # the paired filters list the comparison's images at the tab's thresholds; none without one
    gt = session.entry(failed).pos[:1]
    a, b = results[failed].overlap, overlap(gt, gt)  # wrong, right
    comparison = Comparison(["x", "y"], [a, b], [b, a])
    view.filter = "fixed by B"
    assert filtered_ids(session.entries, results, view, comparison) == ["x"]
    view.filter = "broken by B"
    assert filtered_ids(session.entries, results, view, comparison) == ["y"]
    assert filtered_ids(session.entries, results, view) == []
    x, acc = plots["jaccard"]
    assert (np.diff(acc) <= 1e-9).all()  # accuracy cannot rise with a stricter Jaccard threshold
    _, correct, wrong = plots["scores"]
    assert correct.sum() + wrong.sum() == 6
    s, entry = scored["pcd0000"], session.entries[0]
    assert f"GTs: {len(entry.pos)} positive" in image_summary(s, entry, View())
    assert "**Selected: prediction** (anchor 7)" in details(s, entry, ("pred", 7))
    assert "matched anchor(s)" in details(s, entry, ("gt_pos", 0))


def test_unlabelled_folder_and_single_image(tmp_path, session):
    from PIL import Image

    Image.fromarray(session.image("pcd0001")).save(tmp_path / "photo.jpg")
    entries = open_entries(tmp_path)
    assert [e.id for e in entries] == ["photo"] and entries[0].pos is None
    assert open_entries(tmp_path / "photo.jpg")[0].id == "photo"
    image = session.image("pcd0001")
    s = score(session.detector, session.detector.predict(image), image.shape[:2], None, False)
    assert s.jaccard.shape == (600, 0) and (s.matches == UNMATCHED).all()
    assert "no labels" in image_summary(s, entries[0], View())


def test_unlabelled_candidates_skip_labelled_rejected_and_duplicates(session):
    from grasp_viz.view import review_queue, unlabelled_candidates

    s = session.scored("pcd0006")
    p = s.prediction
    free = unlabelled_candidates(s, np.zeros((0, 5)), np.zeros((0, 5)), 0.0, limit=None)
    assert len(free) > 3 and (np.diff(p.scores[free]) <= 0).all() and p.inside[free].all()
    assert all(np.max(jaccard(p.grasps[[a]], p.grasps[free[:i]]), initial=0) <= 0.5 for i, a in enumerate(free))
    labelled = unlabelled_candidates(s, p.grasps[free[:1]], np.zeros((0, 5)), 0.0, limit=None)
    assert free[0] not in labelled
    rejected = unlabelled_candidates(s, np.zeros((0, 5)), p.grasps[free[1:2]], 0.0, limit=None)
    assert free[1] not in rejected and free[0] in rejected
    queue = review_queue({"pcd0006": s}, {"pcd0006": np.zeros((0, 5))}, {}, 0.0)
    assert [a for _, a, _ in queue] == free[:3].tolist()


def test_handles_and_edits_by_hand():
    from grasp_viz.view import edit_grasp, handle_points

    g = np.array([100.0, 50, 40, 10, 0])  # opening along x from (80, 50) to (120, 50)
    pts = handle_points(g)
    assert pts["p0"].tolist() == [80, 50] and pts["p1"].tolist() == [120, 50] and pts["jaw"].tolist() == [100, 55]
    # drag p1 up to (80, 10): the opening now runs straight up from p0, 40 long -> theta 90 == -90
    e = edit_grasp(g, "p1", (80, 10))
    assert e.tolist() == pytest.approx([80, 30, 40, 10, -90])
    assert edit_grasp(g, "centre", (10, 20)).tolist() == [10, 20, 40, 10, 0]
    assert edit_grasp(g, "jaw", (130, 62)).tolist() == pytest.approx([100, 50, 40, 24, 0])


def test_parse_id_takes_a_cornell_number_in_any_spelling():
    ids = {"pcd0150": 0, "pcd0000": 1, "photo": 2}
    for typed in ("150", "0150", "pcd0150", " pcd0150 ", "PCD0150"):
        assert parse_id(typed, ids) == "pcd0150", typed
    assert parse_id("0", ids) == "pcd0000" and parse_id("photo", ids) == "photo"
    for typed in ("151", "pcd9999", "pcd", "1.5e2", "-150", ""):
        assert parse_id(typed, ids) is None, typed


def test_a_repeated_click_cycles_predictions_and_labels_before_negatives():
    big, small, neg = [100.0, 100, 60, 40, 0], [100.0, 100, 20, 10, 0], [100.0, 100, 10, 8, 0]
    layers = {"gt_neg": (np.array([neg]), np.array([0])),
              "gt_pos": (np.array([big]), np.array(["o3"], dtype=object)),
              "pred": (np.array([small, [300.0, 300, 20, 10, 0]]), np.array([7, 8]))}
    under = hits([100.0, 100], layers)
    assert under == [("pred", 7), ("gt_pos", "o3"), ("gt_neg", 0)]  # the negative is smallest, yet last
    assert next_hit(under, ("pred", 7), repeat=True) == ("gt_pos", "o3")
    assert next_hit(under, ("gt_neg", 0), repeat=True) == ("pred", 7)  # round again
    assert next_hit(under, ("gt_pos", "o3"), repeat=False) == ("pred", 7)  # a click elsewhere starts over
    assert next_hit([], ("pred", 7), repeat=True) is None and hits([0.0, 0], layers) == []


def _deuteranope(rgb):
    """Machado et al. (2009) full deuteranopia on linear RGB."""
    linear = (np.asarray(rgb, float) / 255) ** 2.2
    m = np.array([[0.367322, 0.860646, -0.227968], [0.280085, 0.672501, 0.047413], [-0.011820, 0.042940, 0.968881]])
    return 255 * np.clip(linear @ m.T, 0, 1) ** (1 / 2.2)


def test_the_overlay_palette_stays_distinct_for_colour_blind_eyes_and_on_white():
    from grasp_viz.app.teach import TEACH
    from grasp_viz.view import STYLES, WHITE

    # top-1 is its prediction class drawn thicker: same colour, on purpose
    colours = {name: c for name, (_, c, _) in STYLES.items() if not name.startswith("top1")}
    names = list(colours)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert np.linalg.norm(np.subtract(colours[a], colours[b])) > 60, (a, b)
    assert STYLES["top1_ok"][1] == STYLES["pred_ok"][1] and STYLES["top1_wrong"][1] == STYLES["pred_wrong"][1]
    assert STYLES["top1_ok"][2] > STYLES["pred_ok"][2]
    assert STYLES["crop"][1] != WHITE
    for a, b in (("pred_ok", "pred_wrong"), ("gt_pos", "gt_neg"), ("gt_pos", "corrected"),
                 ("anchors", "cell_anchors"), ("pred_wrong", "gt_neg")):
        assert np.linalg.norm(_deuteranope(colours[a]) - _deuteranope(colours[b])) > 40, (a, b)
    for name, (_, c, _) in TEACH.items():  # the Teach tab's own colours
        assert min(np.linalg.norm(np.subtract(c, b)) for b in colours.values()) > 60, name
    teach = [c for _, c, _ in TEACH.values()]
    assert min(np.linalg.norm(np.subtract(a, b)) for i, a in enumerate(teach) for b in teach[i + 1:]) > 60


def test_the_legend_shows_every_style_once():
    from grasp_viz.view import LAYERS, STYLES, legend_html

    html = legend_html(STYLES)
    for text, colour, _ in STYLES.values():
        assert html.count(f">{text}<") == 1 and f"rgb{colour}" in html
    assert not any("rgb" in label for label in LAYERS.values())


def test_retrain_progress_says_step_elapsed_and_time_left():
    from grasp_viz.view import retrain_progress

    assert retrain_progress(40, 150, 32.0) == "step 40 / 150 · 0:32 elapsed · about 1:28 left"  # 32/40 s a step
    assert retrain_progress(0, 150, 3.0) == "step 0 / 150 · 0:03 elapsed · time left: after the first step"
    assert retrain_progress(149, 150, 124.0) == "step 149 / 150 · 2:04 elapsed · about 0:01 left"
    # the steps done, the run fits the re-ranker and verifier before it ends
    assert retrain_progress(150, 150, 125.0) == "step 150 / 150 · 2:05 elapsed · fitting the re-ranker and verifier"


def test_bar_outline_draws_each_bin_as_a_bar():
    from grasp_viz.view import bar_outline

    x, y = bar_outline(np.array([0.0, 0.5, 1.0]), np.array([2, 3]))
    np.testing.assert_allclose(x, [0.05, 0.05, 0.45, 0.45, 0.55, 0.55, 0.95, 0.95])
    np.testing.assert_allclose(y, [0, 2, 2, 0, 0, 3, 3, 0])
    assert (np.diff(x) >= 0).all()  # uPlot wants x sorted


def test_details_name_the_selection_its_place_and_a_labels_provenance(session):
    from grasp_viz.labels import Label

    s, entry = session.scored("pcd0000"), session.entries[0]
    accepted = Label(entry.pos[0], "accepted", "a4", {}, "shipped model.pt", 0.871, "2026-01-02T03:04:05+00:00")
    text = details(s, entry, ("gt_pos", 0), accepted, (2, 3))
    assert text.startswith("**Selected: GT positive 0** — 2 of 3 under the click")
    assert "- accepted prediction of shipped model.pt, score 0.871, 2026-01-02T03:04:05+00:00" in text
    edited = Label(entry.pos[0], "added", "a5", {"edited_from": 2}, time="t")
    assert "- edited copy of cpos row 2, t" in details(s, entry, ("gt_pos", 0), edited)
    assert "- original (cpos row 1)" in details(s, entry, ("gt_pos", 0), Label(entry.pos[0], "original", "o1"))
    assert "under the click" not in details(s, entry, ("pred", 3), None, (1, 1))
