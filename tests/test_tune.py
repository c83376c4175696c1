import json

import pytest
import torch

from grasp_viz import tune as tune_module
from grasp_viz.cornell import open_cornell
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.splits import image_folds
from grasp_viz.train import TrainConfig
from grasp_viz.tune import report, tune

IDS = open_cornell(DEMO_ROOT).ids  # 30 images: folds of 6, training sides of 24, validation parts of 6


def base(tmp_path):
    return TrainConfig(rerank=False, iterations=2, batch_size=2, warmup=1, pretrained=None, out=tmp_path, progress=False)


def test_attempts_score_validation_parts_only_and_resume(tmp_path, monkeypatch):
    summary = tune(base(tmp_path), only=["k = 4 anchors", "2x iterations"], folds=(0, 1))
    attempts = summary["attempts"]
    assert list(attempts) == ["baseline", "test-time full image", "2x iterations", "k = 4 anchors"]
    folds = image_folds(IDS, 5, 0)
    for attempt in attempts.values():
        assert [r["fold"] for r in attempt["per_fold"]] == [0, 1]
        for result in attempt["per_fold"]:
            assert len(result["val_ids"]) == 6 and not set(result["val_ids"]) & set(folds[result["fold"]])
            assert 0 <= result["top1"] <= 1
        assert attempt["mean"] == pytest.approx(sum(r["top1"] for r in attempt["per_fold"]) / 2)
    # one split for all attempts: they differ in the recipe, not in the images they are scored on
    assert attempts["k = 4 anchors"]["per_fold"][0]["val_ids"] == attempts["baseline"]["per_fold"][0]["val_ids"]
    k4 = torch.load(tmp_path / "k-4-anchors" / "fold0" / "last.pt", weights_only=True)
    longer = torch.load(tmp_path / "2x-iterations" / "fold1" / "last.pt", weights_only=True)
    assert len(k4["anchors"]["angles"]) == 4 and attempts["k = 4 anchors"]["changes"] == {"k": 4}
    assert longer["step"] == 4 and attempts["2x iterations"]["changes"] == {"iterations": 4, "eval_every": 4}
    assert attempts["baseline"]["changes"] == {}
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    assert "k = 4 anchors" in report(summary) and "points)" in report(summary)

    def no_training(cfg):
        raise AssertionError("a fold that was run must be read back, not retrained")

    monkeypatch.setattr(tune_module, "train_or_resume", no_training)
    assert tune(base(tmp_path), only=["k = 4 anchors", "2x iterations"], folds=(0, 1)) == summary


def test_unknown_attempt_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="unknown attempts \\['anchor 40'\\]"):
        tune(base(tmp_path), only=["anchor 40"])
