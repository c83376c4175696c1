"""The embedded detector in model/: what serve, eval and predict load when given nothing."""

import json
import re

import pytest

from grasp_viz.cli import main
from grasp_viz.cornell import open_cornell
from grasp_viz.data import cornell_items, image_hash
from grasp_viz.detector import DEFAULT_CHECKPOINT, Detector
from grasp_viz.evaluate import evaluate_items
from grasp_viz.paths import DEMO_ROOT, MODEL_DIR

CARD = (MODEL_DIR / "README.md").read_text()


def card_accuracy(row: str) -> float:
    """The top-1 % that the model card's results table gives for ``row`` (as shipped: re-ranked)."""
    match = re.search(rf"^\| {re.escape(row)} \|.*?\| ([0-9.]+) % \|", CARD, re.MULTILINE)  # the first % column
    assert match, f"model/README.md has no results row {row!r}"
    return float(match.group(1))


@pytest.fixture(scope="module")
def shipped():
    return Detector.load()


def test_the_shipped_checkpoint_is_the_papers_head_on_mobilenet_and_small(shipped):
    assert DEFAULT_CHECKPOINT.stat().st_size < 30e6  # "tens of MB at most"
    assert shipped.meta["model"]["backbone"] == "mobilenet_v2"
    assert shipped.anchors.size == 54.0 and shipped.anchors.angles == (75.0, 45.0, 15.0, -15.0, -45.0, -75.0)
    assert "optimizer" not in shipped.meta  # inference weights only


def test_the_cards_demo_accuracy_is_what_the_shipped_model_scores(shipped):
    dataset = open_cornell(DEMO_ROOT)
    result = evaluate_items(shipped, cornell_items(dataset, dataset.ids))
    assert 100 * result.accuracy == pytest.approx(card_accuracy("demo set"), abs=0.05)
    assert result.accuracy >= 0.8  # the out-of-the-box tool shows sensible grasps


def test_the_cards_cornell_accuracy_is_what_the_shipped_model_scores(shipped, cornell_root):
    dataset = open_cornell(cornell_root)
    result = evaluate_items(shipped, cornell_items(dataset, dataset.ids))
    assert len(dataset.ids) == 100
    assert 100 * result.accuracy == pytest.approx(card_accuracy("Cornell folder 01"), abs=0.05)


def test_predict_on_a_cornell_folder_needs_no_other_argument(cornell_root, tmp_path, capsys):
    assert main(["predict", str(cornell_root / "01")]) == 0
    images = json.loads(capsys.readouterr().out)["images"]
    assert len(images) == 100 and images[0]["image"] == "pcd0100r.png"
    shipped, dataset = Detector.load(), open_cornell(cornell_root)
    for image, id in zip(images, dataset.ids):
        prediction = shipped.predict(dataset.load_image(id))
        # --top 10, best first: the 10 best by score, in the order the shipped re-ranker gives them
        assert [g["x"] for g in image["grasps"]] == prediction.grasps[prediction.ranked, 0].tolist()
        by_score = prediction.score_order()
        assert sorted(prediction.ranked) == sorted(by_score[prediction.inside[by_score]][:10])
        x, y = image["grasps"][0]["x"], image["grasps"][0]["y"]
        assert 160 <= x <= 480 and 80 <= y <= 400  # the top-1 lies in the centre crop it was found in


def test_the_shipped_model_does_well_on_images_it_never_trained_on(shipped, cornell_root, tmp_path):
    """Floors, not only the card's figures: 30 new demo scenes (the card's 100.0 %) and folder
    01's 10 validation images (10 of 10 for the model shipped)."""
    from grasp_viz.demo import generate

    generate(tmp_path / "unseen", seed=1)
    unseen = open_cornell(tmp_path / "unseen")
    trained = set(shipped.meta["trained_on"])
    items = cornell_items(unseen, unseen.ids)
    assert not any(image_hash(item.image) in trained for item in items)
    result = evaluate_items(shipped, items)
    assert 100 * result.accuracy == pytest.approx(card_accuracy(
        "30 new demo scenes (`python -m grasp_viz.demo unseen --seed 1`)"), abs=0.05)
    assert result.accuracy >= 0.75
    val = cornell_items(open_cornell(cornell_root), shipped.meta["ids"]["val"])
    assert len(val) == 10 and not any(image_hash(item.image) in trained for item in val)
    assert evaluate_items(shipped, val).accuracy >= 0.8


def test_eval_recognises_training_images_by_content_under_any_path(cornell_root, tmp_path, capsys):
    copy = tmp_path / "elsewhere"
    copy.mkdir()
    for f in (cornell_root / "01").iterdir():
        (copy / f.name.replace("pcd01", "img01")).write_bytes(f.read_bytes())  # other path, other names
    assert main(["eval", "--dataset", str(copy)]) == 0
    assert "warning: 90 of these 100 images were in the checkpoint's training set" in capsys.readouterr().err
    assert main(["eval"]) == 0  # the demo set joined training whole
    assert "warning: 30 of these 30 images" in capsys.readouterr().err


def test_the_card_counts_the_training_images_the_checkpoint_records(shipped, crops_root):
    from grasp_viz.crops import open_crops

    crops = len(open_crops(crops_root))
    recorded = len(shipped.meta["trained_on"])
    # the recipe's training side: folder 01 less its validation part, the demo set, the crops
    assert recorded == len(shipped.meta["ids"]["train"]) + len(open_cornell(DEMO_ROOT)) + crops
    card = " ".join(CARD.replace(",", "").split())
    assert f"lists its {recorded} training images" in card and f"the {crops} crops" in card
