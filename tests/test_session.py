"""The session's per-image results: failure causes, label corrections, a second model."""

import json

import numpy as np
import pytest
import torch

from grasp_viz.anchors import AnchorConfig
from grasp_viz.causes import ANGLE, MISSING_LABEL, NO_PREDICTION, OFF_OBJECT, SIZE_OFFSET, cause_counts
from grasp_viz.cornell import open_cornell
from grasp_viz.detector import Detector, checkpoint_dict
from grasp_viz.labels import LabelStore
from grasp_viz.network import FCGN
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.predictions import FIELDS, Predictions, load_predictions
from grasp_viz.session import Session, compare_sessions, open_entries, second_model
from grasp_viz.view import View, top1_correct

ENTRIES = open_entries(DEMO_ROOT)[:3]  # pcd0000, pcd0001, pcd0002
GT = {e.id: e.pos[0] for e in ENTRIES}
# Far from every demo GT: those lie in the centre crop, x 160-480, y 80-400 (>= 126 px away).
FAR = np.array([600.0, 440, 30, 15, 0])


@pytest.fixture(scope="module")
def detector():
    torch.manual_seed(0)
    return Detector(FCGN().eval(), AnchorConfig(), {})


def predictions(grasps: dict) -> dict[str, Predictions]:
    """By image id, one grasp of score 0.9 (or none for ``None``)."""
    return {f"{id}r.png": Predictions(np.zeros((0, 5)) if g is None else np.array([g]), np.zeros(0) if g is None else
                                      np.array([0.9])) for id, g in grasps.items()}


def write_predictions(path, grasps: dict) -> None:
    path.write_text(json.dumps({"images": [
        {"image": f"{id}r.png", "grasps": [] if g is None else [dict(zip(FIELDS, [*map(float, g), 0.9]))]}
        for id, g in grasps.items()]}))


def test_results_and_causes_of_a_hand_made_set(detector):
    # pcd0000 right on its first GT; pcd0001 far off every GT; pcd0002 without predictions.
    a = Session(ENTRIES, detector, predictions=predictions({"pcd0000": GT["pcd0000"], "pcd0001": FAR, "pcd0002": None}))
    assert a.results() == {} and not a.predicted("pcd0000")
    for e in ENTRIES:
        a.result(e.id)
    results = a.results()
    assert list(results) == ["pcd0000", "pcd0001", "pcd0002"] and a.predicted("pcd0002")
    assert results["pcd0000"].correct() and results["pcd0000"].cause() is None
    assert results["pcd0001"].score == 0.9 and np.array_equal(results["pcd0001"].top1, FAR)
    assert results["pcd0002"].top1 is None and np.isnan(results["pcd0002"].score)
    causes = [r.cause() for r in results.values()]
    assert [c and c.kind for c in causes] == [None, OFF_OBJECT, NO_PREDICTION]
    assert cause_counts(causes) == {ANGLE: 0, SIZE_OFFSET: 0, OFF_OBJECT: 1, MISSING_LABEL: 0, NO_PREDICTION: 1}
    # The thresholds are the caller's: at Jaccard > 1.0 nothing passes, pcd0000 fails on size/offset
    # (the right angle on its own GT, Jaccard 1).
    assert results["pcd0000"].cause(jaccard_threshold=1.0).kind == SIZE_OFFSET


def test_a_result_is_the_scored_top1(detector):
    session = Session(ENTRIES[:1], detector)
    r, s = session.result("pcd0000"), session.scored("pcd0000")
    assert np.array_equal(r.top1, s.prediction.grasps[s.top1]) and r.score == s.prediction.scores[s.top1]
    assert np.array_equal(r.overlap.jaccard[0], s.jaccard[s.top1])
    assert np.array_equal(r.overlap.angle[0], s.angle[s.top1])
    for j, a in ((0.25, 30.0), (0.1, 60.0), (0.05, 90.0), (0.0, 91.0)):
        assert r.correct(j, a) == top1_correct(s, View(jaccard_threshold=j, angle_threshold=a))


def test_a_label_correction_rescores_at_once(detector, tmp_path):
    store = LabelStore(tmp_path / "labels", open_cornell(DEMO_ROOT))
    session = Session(ENTRIES, detector, labels=store, predictions=predictions({"pcd0001": FAR}))
    assert session.result("pcd0001").cause().kind == OFF_OBJECT
    store.add("pcd0001", FAR)  # the prediction was a good grasp after all
    assert session.results()["pcd0001"].correct() and session.result("pcd0001").cause() is None
    assert len(session.result("pcd0001").gts) == len(ENTRIES[1].pos) + 1


def test_a_second_model_from_predictions_fixed_broken_both_wrong(detector, tmp_path):
    a = Session(ENTRIES, detector, predictions=predictions({"pcd0000": GT["pcd0000"], "pcd0001": FAR, "pcd0002": None}))
    write_predictions(tmp_path / "b.json", {"pcd0000": FAR, "pcd0001": GT["pcd0001"], "pcd0002": FAR})
    b = second_model(a, tmp_path / "b.json")
    assert b.model == "predictions b.json" and b.entries is a.entries and b.detector is a.detector
    for id in ("pcd0000", "pcd0001", "pcd0002"):
        a.result(id)
    for id in ("pcd0000", "pcd0001"):
        b.result(id)
    assert compare_sessions(a, b).ids == ["pcd0000", "pcd0001"]  # only the images both have scored
    b.result("pcd0002")
    c = compare_sessions(a, b)
    assert (c.fixed(), c.broken(), c.both_wrong(), c.both_right()) == (["pcd0001"], ["pcd0000"], ["pcd0002"], [])
    cell = c.cell()
    assert (cell.a, cell.b, cell.fixed, cell.broken, cell.p_value) == (1 / 3, 1 / 3, 1, 1, 1.0)
    np.testing.assert_array_equal(load_predictions(tmp_path / "b.json")["pcd0002r.png"].grasps, [FAR])


def test_a_second_model_from_a_checkpoint(detector, tmp_path):
    torch.save(checkpoint_dict(FCGN(), AnchorConfig()), tmp_path / "other.pt")
    a = Session(ENTRIES, detector, cache_dir=tmp_path / "cache")
    b = second_model(a, tmp_path / "other.pt")
    assert b.model == "other.pt" and b.external is None and b.cache_dir == a.cache_dir
    assert b.detector.meta["path"] == str(tmp_path / "other.pt")


def test_a_results_cause_is_worked_out_once_per_thresholds(monkeypatch):
    import grasp_viz.session as session_module

    calls = []
    real = session_module.failure_cause
    monkeypatch.setattr(session_module, "failure_cause", lambda *a: calls.append(a[-3:]) or real(*a))
    gts = np.array([[100.0, 100, 40, 20, 0]])
    result = session_module.Result(np.array([100.0, 100, 40, 20, 60]), 0.9, True, gts,
                                   session_module.overlap(np.array([100.0, 100, 40, 20, 60]), gts))
    assert result.cause().kind == result.cause().kind  # 60 deg off: an angle error, asked twice
    assert result.cause(angle_threshold=70.0) is None  # other thresholds: worked out anew
    assert len(calls) == 2 and calls[1][1] == 70.0
