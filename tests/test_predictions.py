"""Predictions of a detector that is not FCGN, read from the JSON that `grasp-viz predict`
writes: checked on load, scored by `eval --predictions`, shown by the app."""

import json

import numpy as np
import pytest

from grasp_viz.cli import main
from grasp_viz.cornell import load_image, open_cornell
from grasp_viz.geometry import grasps_to_corners, normalize_angle
from grasp_viz.metric import accuracy, top1_overlaps
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.predictions import FIELDS, SCHEMA, load_predictions

DATA = open_cornell(DEMO_ROOT)


def principal_axis_grasp(image: np.ndarray) -> np.ndarray:
    """A baseline that is not FCGN: the object is what differs from the table's median
    colour; grasp it at its centre of mass, closing across its principal axis."""
    distance = np.abs(image.astype(float) - np.median(image.reshape(-1, 3), axis=0)).sum(-1)
    ys, xs = np.nonzero(distance > 60)
    points = np.stack([xs, ys], 1).astype(float)
    centre = points.mean(0)
    _, vectors = np.linalg.eigh(np.cov((points - centre).T))
    across = vectors[:, 0]  # the minor axis: the jaws close along it
    extent = np.ptp((points - centre) @ across)
    theta = normalize_angle(np.degrees(np.arctan2(-across[1], across[0])))  # CCW on screen, y down
    return np.array([*centre, 1.4 * extent, 20.0, theta])


def baseline_file(path, ids, corners=True) -> None:
    images = []
    for id in ids:
        g = principal_axis_grasp(load_image(DATA[id].image_path))
        grasps = [g, g + [25, 0, 0, 0, 0]]  # and a worse one, shifted
        images.append({"image": DATA[id].image_path.name, "grasps": [
            {**dict(zip(FIELDS, [*map(float, q), s])), **({"corners": grasps_to_corners(q).tolist()} if corners else {})}
            for q, s in zip(grasps, (0.9, 0.4))]})
    path.write_text(json.dumps({"images": images}))


def test_the_baseline_is_scored_like_any_model(tmp_path, capsys):
    ids = DATA.ids[:20]  # the other 10 images have no predictions: they fail
    baseline_file(tmp_path / "baseline.json", ids)
    assert main(["eval", "--predictions", str(tmp_path / "baseline.json"), "--json"]) == 0
    out, err = capsys.readouterr()
    result = json.loads(out)
    top1 = [principal_axis_grasp(load_image(DATA[i].image_path)) for i in ids] + [None] * 10
    expected = accuracy(top1_overlaps(top1, [DATA[i].pos for i in DATA.ids]))
    assert result["images"] == 30 and result["accuracy"] == pytest.approx(expected)
    assert 0 < expected <= 20 / 30  # it grasps some objects (6 of 20 here); the 10 without predictions fail
    assert all(i in result["failures"] for i in DATA.ids[20:])
    assert "predictions for 20 of 30 images; 10 without predictions (first: pcd0020r.png)" in err


def test_predict_output_reads_back_and_matches_the_schema(tmp_path):
    assert main(["predict", str(DEMO_ROOT / "pcd0003r.png"), "--output", str(tmp_path / "p.json")]) == 0
    (p,) = load_predictions(tmp_path / "p.json").values()
    written = json.loads((tmp_path / "p.json").read_text())["images"][0]["grasps"]
    np.testing.assert_allclose(p.grasps, [[g[k] for k in FIELDS[:5]] for g in written])
    schema = json.loads(SCHEMA.read_text())
    item = schema["properties"]["images"]["items"]["properties"]["grasps"]["items"]
    assert tuple(item["required"]) == FIELDS and set(written[0]) <= set(item["properties"])


GOOD = {"x": 320.0, "y": 240.0, "w": 40.0, "h": 20.0, "theta": 30.0, "score": 0.9}


@pytest.mark.parametrize("images, message", [
    ([{"image": "pcd0000r.png", "grasps": [{k: v for k, v in GOOD.items() if k != "theta"}]}],
     "image pcd0000r.png, grasp 0: 'theta' must be a finite number, got None"),
    ([{"image": "pcd0000r.png", "grasps": [{**GOOD, "x": float("nan")}]}], "grasp 0: 'x' must be a finite number, got nan"),
    ([{"image": "pcd0000r.png", "grasps": [GOOD, {**GOOD, "score": 1.5}]}], "grasp 1: 'score' must be in [0, 1]"),
    ([{"image": "pcd0000r.png", "grasps": [{**GOOD, "w": 0}]}], "'w' and 'h' must be positive"),
    # corners of theta = -30 (another sign convention) beside theta = 30
    ([{"image": "pcd0000r.png", "grasps": [{**GOOD, "corners": grasps_to_corners(np.array([320, 240, 40, 20, -30.0])).tolist()}]}],
     "'corners' are 20.0 px from the rectangle"),  # p0 (297.7, 241.3) against (307.7, 221.3), by hand
    ([{"image": "pcd0000r.png"}], "image pcd0000r.png: 'grasps' must be a list"),
    ([{"grasps": []}], "images[0]: 'image' (the image's file name) is missing"),
    ([{"image": "pcd0000r.png", "grasps": []}, {"image": "pcd0000r.png", "grasps": []}], "pcd0000r.png: listed twice"),
    ([{"image": "nothing.png", "grasps": [GOOD]}], "none of its 1 images is in the dataset (first: nothing.png)"),
])
def test_a_bad_predictions_file_is_one_error_naming_file_image_and_field(tmp_path, capsys, images, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"images": images}))
    assert main(["eval", "--predictions", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: " in err and message in err and "Traceback" not in err


def test_corners_may_start_on_either_jaw(tmp_path):
    turned = grasps_to_corners(np.array([320, 240, 40, 20, 30.0]))[[2, 3, 0, 1]]  # the same rectangle, p0 at the other end
    (tmp_path / "p.json").write_text(json.dumps({"images": [{"image": "pcd0000r.png", "grasps": [{**GOOD, "corners": turned.tolist()}]}]}))
    np.testing.assert_allclose(load_predictions(tmp_path / "p.json")["pcd0000r.png"].grasps, [[320, 240, 40, 20, 30]])


def test_the_app_shows_and_scores_another_detectors_predictions(tmp_path):
    from apptools import raw_tabs, running, untrained_detector, wait_for

    from grasp_viz.session import Session, open_entries

    baseline_file(tmp_path / "baseline.json", DATA.ids[:20], corners=False)
    predictions = load_predictions(tmp_path / "baseline.json")
    session = Session(open_entries(DEMO_ROOT), untrained_detector(), model="predictions baseline.json",
                      predictions=predictions)
    with running(session, score=True) as app, raw_tabs(app, 1) as (tab,):
        assert app.retrain.retrainer is None  # retraining is for the embedded model
        layers_note = tab.handles["external"].content
        assert "the embedded model's" in layers_note
        assert "predictions for 20 of 30 images; 10 without predictions (first: pcd0020r.png)" in layers_note
        wait_for(lambda: len(app.scored()) == 30, timeout=120, what="every image scored")
        s = app.session.scored("pcd0003")
        np.testing.assert_allclose(s.prediction.grasps, predictions["pcd0003r.png"].grasps)
        assert s.top1 == 0 and len(s.anchors) == 600  # the embedded model's anchors, for their layers
        tab.view.layers |= {"anchors", "matched"}
        tab.view.filter = "failures"
        app.mark(tab.client.client_id)
        failures = app.shown_ids(tab.view)
        assert set(DATA.ids[20:]) <= set(failures) and app.session.scored("pcd0025").top1 is None
        wait_for(lambda: "model **predictions baseline.json**" in tab.handles["position"].content, what="the header")
        wait_for(lambda: tab.shown and tab.shown[0] in failures, what="a failure drawn")
        app.browse.show(tab.client.client_id, "pcd0003")
        wait_for(lambda: tab.shown and tab.shown[0] == "pcd0003" and "pred" in tab.drawn, what="pcd0003 drawn")
        assert tab.drawn["pred"][1].tolist() == [0, 1]  # both scores >= 0.3, best first
        tab.view.layers = {"predictions"}  # a click then hits the prediction, not a smaller GT
        app.mark(tab.client.client_id)
        wait_for(lambda: "gt_pos" not in tab.drawn, what="predictions only")
        app.selection.click(tab.client.client_id, predictions["pcd0003r.png"].grasps[0, :2])
        wait_for(lambda: "from the predictions file" in tab.handles["details"].content, what="the details")
