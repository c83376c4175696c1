import numpy as np

from grasp_viz.cornell import open_cornell
from grasp_viz.data import Item, cornell_items
from grasp_viz.detector import DEFAULT_CHECKPOINT, Detector
from grasp_viz.evaluate import evaluate_items, evaluate_predictions, first_correct
from grasp_viz.metric import is_correct
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.predictions import Predictions

GT = np.array([[100.0, 100.0, 40.0, 20.0, 0.0]])
RIGHT = [100.0, 102.0, 40.0, 20.0, 5.0]  # 2 px and 5 deg off the GT: passes
TURNED = [100.0, 100.0, 40.0, 20.0, 45.0]  # same rectangle turned by 45 deg: fails
FAR = [300.0, 300.0, 40.0, 20.0, 0.0]  # no overlap: fails


def test_first_correct_is_the_rank_of_the_first_candidate_that_passes():
    assert first_correct(np.array([RIGHT, FAR]), GT) == 1
    assert first_correct(np.array([TURNED, FAR, RIGHT, RIGHT]), GT) == 3
    assert first_correct(np.array([TURNED, FAR]), GT) == 0
    assert first_correct(np.zeros((0, 5)), GT) == 0 and first_correct(np.array([RIGHT]), np.zeros((0, 5))) == 0


def test_top_k_counts_a_right_grasp_among_the_k_best_in_score_order():
    image = np.zeros((480, 640, 3), np.uint8)
    items = [Item(f"i{n}", image, GT) for n in range(4)]
    predictions = {  # scores out of order: the ranks follow the scores, not the file's order
        "a.png": Predictions(np.array([FAR, RIGHT]), np.array([0.1, 0.9])),  # rank 1
        "b.png": Predictions(np.array([RIGHT, TURNED, FAR]), np.array([0.2, 0.9, 0.5])),  # rank 3
        "c.png": Predictions(np.array([FAR] * 5 + [RIGHT]), np.linspace(1, 0.5, 6)),  # rank 6
        # "d.png" has no predictions: rank 0
    }
    result = evaluate_predictions(items, predictions, ["a.png", "b.png", "c.png", "d.png"])
    assert result.ranks.tolist() == [1, 3, 6, 0]
    assert result.top_k() == {1: 0.25, 3: 0.5, 5: 0.5, 10: 0.75}
    assert result.top_k()[1] == result.accuracy
    summary = result.to_json()
    assert summary["top_k"] == {"1": 0.25, "3": 0.5, "5": 0.5, "10": 0.75}
    assert [i["rank"] for i in summary["per_image"]] == [1, 3, 6, 0]
    assert "a right grasp among the best 1: 25.00 %, 3: 50.00 %, 5: 50.00 %, 10: 75.00 %" in result.report()


def test_a_detectors_ranks_follow_its_top1_order():
    data = open_cornell(DEMO_ROOT)
    items = cornell_items(data, data.ids[:6])
    detector = Detector.load(DEFAULT_CHECKPOINT)
    result = evaluate_items(detector, items)
    assert result.top_k()[1] == result.accuracy and result.top_k()[10] >= result.top_k()[3] >= result.accuracy
    for item, rank in zip(items, result.ranks):  # the rank again, from the prediction's own order
        p = detector.predict(item.image)
        ok = is_correct(p.grasps[p.order()[:10]], item.grasps)
        assert rank == (int(np.argmax(ok)) + 1 if ok.any() else 0)
