import json
import math

import numpy as np
import pytest

from grasp_viz.cli import main
from grasp_viz.compare import sign_test
from grasp_viz.crossval import cross_validate
from grasp_viz.detector import Prediction
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.rerank import FEATURES, Reranker, features, fit, measure, rerank, total
from grasp_viz.train import TrainConfig

from test_crossval import unlisted_shipped_weights


def three_and_one_outside() -> Prediction:
    """Candidates 0 and 1 are one grasp 1 px and 5 deg apart; 2 is elsewhere; 3 scores best
    but sticks out of the input."""
    grasps = np.array([[100, 100, 40, 20, 0], [101, 100, 40, 20, 5], [300, 300, 30, 30, 80], [320, 240, 40, 20, 0]],
                      dtype=float)
    deltas = np.array([[0.1, -0.2, 0, 0, 0.5], [-0.3, 0, 0, 0, -0.1], [0, 0, 0, 0, 0], [0, 0, 0, 0, 0]])
    return Prediction(grasps, np.array([0.8, 0.6, 0.5, 0.9]), grasps, deltas, np.array([True, True, True, False]),
                      (1, 1))


def test_features_of_hand_made_candidates():
    top, x = features(three_and_one_outside(), (480, 640))
    assert top.tolist() == [0, 1, 2]  # the outside one is no candidate
    column = {name: x[:, i] for i, name in enumerate(FEATURES)}
    np.testing.assert_allclose(column["logit"], [math.log(4), math.log(1.5), 0], atol=1e-12)
    assert column["rank"].tolist() == [0, 1, 2]
    np.testing.assert_allclose(column["cluster"], [1.4, 1.4, 0.5])  # 0 and 1 agree with each other
    np.testing.assert_allclose(column["log_w"], np.log([40, 40, 30]))
    np.testing.assert_allclose(column["log_h"], np.log([20, 20, 30]))
    np.testing.assert_allclose(column["log_aspect"], np.log([2, 2, 1]))
    assert column["abs_t_theta"].tolist() == [0.5, 0.1, 0] and column["abs_tx"].tolist() == [0.1, 0.3, 0]
    assert column["abs_ty"].tolist() == [0.2, 0, 0]
    # from the image centre (319.5, 239.5), in units of 160 px
    np.testing.assert_allclose(column["centre_distance"], np.hypot([219.5, 218.5, 19.5], [139.5, 139.5, 60.5]) / 160)
    np.testing.assert_allclose(column["gap"], [0, 0.2, 0.3])


def test_rerank_puts_the_best_logit_first_and_keeps_the_rest_in_order():
    weights = np.zeros(len(FEATURES))
    weights[FEATURES.index("abs_tx")] = 1.0
    by_tx = Reranker(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), weights, 0.0)
    assert rerank(three_and_one_outside(), (480, 640), by_tx).tolist() == [1, 0, 2, 3]
    ties = Reranker(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), np.zeros(len(FEATURES)), 0.0)
    assert rerank(three_and_one_outside(), (480, 640), ties).tolist() == [0, 1, 2, 3]  # ties: the plain order


def test_fit_learns_which_feature_marks_the_right_candidate_and_is_deterministic():
    rng = np.random.default_rng(0)
    per_image, labels = [], []
    for _ in range(60):  # the right candidate of each image is the one with the largest |t_theta|
        x = rng.normal(size=(10, len(FEATURES)))
        right = rng.integers(10)
        x[right, FEATURES.index("abs_t_theta")] += 8
        per_image.append(x)
        labels.append(np.arange(10) == right)
    reranker = fit(per_image, labels)
    assert np.argmax(np.abs(reranker.weights)) == FEATURES.index("abs_t_theta") and reranker.weights.max() > 0
    assert all(np.argmax(reranker.logits(x)) == np.flatnonzero(y)[0] for x, y in zip(per_image, labels))
    again = fit(per_image, labels)
    assert again.weights.tolist() == reranker.weights.tolist() and again.bias == reranker.bias
    with pytest.raises(ValueError, match="11 features"):
        fit([np.zeros((3, 4))], [np.zeros(3, bool)])


def test_measure_pairs_each_fold_with_the_cross_validations_own_scores(tmp_path, capsys):
    cfg = TrainConfig(split="image", folds=5, iterations=1, batch_size=2, warmup=1,
                      init=unlisted_shipped_weights(tmp_path / "init.pt"), lr=1e-12, val_fraction=0.2,
                      progress=False, eval_every=10, out=tmp_path / "cv")
    cv = cross_validate(cfg, folds=[1, 4])
    summary = measure(tmp_path / "cv", DEMO_ROOT)
    assert [f["fold"] for f in summary["folds"]] == [1, 4]
    for fold, last in zip(summary["folds"], cv["last_step"]["per_fold"]):
        # the plain top-1 is the one cv scored, image by image
        assert fold["test"]["plain"] == sum(i["correct"] for i in last["per_image"])
        assert fold["validation"]["plain"] == sum(i["correct"] for i in last["validation"]["per_image"])
        for part in ("test", "validation"):
            p = fold[part]
            assert p["reranked"] - p["plain"] == len(p["fixed"]) - len(p["broken"])
        assert not set(fold["test"]["fixed"]) & {i["id"] for i in last["per_image"] if i["correct"]}
    tested = summary["test"]
    assert tested["images"] == 12 and tested["p"] == sign_test(tested["fixed"], tested["broken"])
    # the mean over folds, as cv's summary gives it: its own plain mean is cv's last-step accuracy
    assert tested["plain_top1"]["mean"] == pytest.approx(cv["last_step"]["table_i_jaccard_at_30deg"]["0.25"]["mean"])
    capsys.readouterr()  # what cv printed
    assert main(["cv-rerank", str(tmp_path / "cv"), "--dataset", str(DEMO_ROOT)]) == 0
    assert json.loads((tmp_path / "cv" / "rerank.json").read_text()) == json.loads(json.dumps(summary))
    printed = capsys.readouterr().out
    assert printed.splitlines()[0].startswith(f"fold 1: test {summary['folds'][0]['test']['plain']} -> ")
    assert (f"test, 2 folds: top-1 {100 * tested['plain_top1']['mean']:.1f} -> "
            f"{100 * tested['reranked_top1']['mean']:.1f} ± ") in printed
    assert f"sign test p = {tested['p']:.2f}" in printed
    assert main(["cv-rerank", str(tmp_path), "--dataset", str(DEMO_ROOT)]) == 2
    assert "holds no fold<F>/last.pt" in capsys.readouterr().err


def test_folds_add_up_per_image_and_average_per_fold():
    parts = [{"images": 20, "plain": 15, "reranked": 18, "fixed": ["a", "b", "c"], "broken": []},
             {"images": 10, "plain": 9, "reranked": 8, "fixed": [], "broken": ["d"]}]
    t = total(parts)
    assert (t["images"], t["plain"], t["reranked"], t["fixed"], t["broken"]) == (30, 24, 26, 3, 1)
    assert t["p"] == 0.625  # 2 * (1 + 4) / 16
    assert t["plain_top1"] == pytest.approx({"mean": 0.825, "std": 0.075})  # 75 and 90 %
    assert t["reranked_top1"] == pytest.approx({"mean": 0.85, "std": 0.05})  # 90 and 80 %
    assert t["change"] == pytest.approx({"mean": 0.025, "std": 0.125})  # +15 and -10 points
