import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest

from grasp_viz.detector import Prediction
from grasp_viz.rerank import FEATURES, Reranker, features, fit, rerank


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
    by_tx = Reranker(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), weights)
    prediction = three_and_one_outside()
    assert rerank(prediction, (480, 640), by_tx).tolist() == [1, 0, 2]  # the candidates inside, by |tx|
    assert replace(prediction, ranked=np.array([1, 0, 2])).order().tolist() == [1, 0, 2, 3]  # then the others
    ties = Reranker(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), np.zeros(len(FEATURES)))
    assert rerank(prediction, (480, 640), ties).tolist() == [0, 1, 2]  # ties: the plain order
    assert replace(prediction, ranked=np.array([2])).order().tolist() == [2, 0, 1, 3]
    assert prediction.order().tolist() == prediction.score_order().tolist() == [0, 1, 2, 3]  # none: by score


def test_a_reranker_survives_its_json_and_a_bad_one_is_refused_naming_the_file():
    rng = np.random.default_rng(1)
    reranker = Reranker(rng.normal(size=len(FEATURES)), rng.uniform(0.5, 2, len(FEATURES)),
                        rng.normal(size=len(FEATURES)))
    back = Reranker.from_json(json.loads(json.dumps(reranker.to_json())), "m.pt")
    x = rng.normal(size=(10, len(FEATURES)))
    assert back.logits(x).tolist() == reranker.logits(x).tolist()
    good = reranker.to_json()
    for bad, why in (([], "is not a dict"), ({**good, "extra": 1}, "is not a dict"),
                     ({**good, "features": good["features"][:-1]}, "was fitted on the features"),
                     ({**good, "weights": good["weights"][:3]}, "does not have 11 numbers"),
                     ({**good, "mean": ["a"] * len(FEATURES)}, "holds something other than numbers"),
                     ({**good, "weights": [float("nan")] * len(FEATURES)}, "holds a non-finite"),
                     ({**good, "std": [0.0] * len(FEATURES)}, "holds a non-finite number or a std that is not positive")):
        with pytest.raises(ValueError, match=f"^m.pt has a re-ranker that {re.escape(why)}"):
            Reranker.from_json(bad, "m.pt")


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
    assert again.weights.tolist() == reranker.weights.tolist()
    with pytest.raises(ValueError, match="11 features"):
        fit([np.zeros((3, 4))], [np.zeros(3, bool)])
    nothing_right = fit(per_image, [np.zeros(10, bool) for _ in per_image])  # no image teaches an order
    assert not nothing_right.weights.any()  # all ties: the plain order


