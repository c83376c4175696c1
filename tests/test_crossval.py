import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from grasp_viz.causes import CAUSES
from grasp_viz.cornell import open_cornell
from grasp_viz.cli import main
from grasp_viz.compare import sign_test
from grasp_viz.crossval import (VerifierLever, cross_validate, held_out, pair_folds, pairs_report, part_counts,
                                pooled, read_summary, report, reranker_pooled, reranker_total, top1s)
from grasp_viz.data import cornell_items, image_hash
from grasp_viz.detector import DEFAULT_CHECKPOINT, Detector, Prediction
from grasp_viz.evaluate import evaluate_items
from grasp_viz.loss import fcgn_loss
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.rerank import FEATURES, Reranker
from grasp_viz.train import TrainConfig, split_ids


def test_cross_validation_summary_is_the_mean_and_spread_of_the_folds(tmp_path):
    cfg = TrainConfig(rerank=False, split="object", folds=5, iterations=1, batch_size=2, warmup=1, pretrained=None,
                      val_fraction=0, progress=False, eval_every=10, out=tmp_path)
    summary = cross_validate(cfg, folds=[0, 3])
    assert summary["folds"] == [0, 3] and len(summary["per_fold"]) == 2
    per = [r["table_i_jaccard_at_30deg"]["0.25"] for r in summary["per_fold"]]
    assert summary["table_i_jaccard_at_30deg"]["0.25"]["mean"] == pytest.approx(sum(per) / 2)
    assert summary["table_i_jaccard_at_30deg"]["0.25"]["std"] == pytest.approx(abs(per[0] - per[1]) / 2)
    # the two held-out folds share no image
    assert sum(r["images"] for r in summary["per_fold"]) == len({i["id"] for r in summary["per_fold"]
                                                                  for i in r["per_image"]})
    assert json.loads((tmp_path / "summary.json").read_text())["split"] == "object"
    assert "Table II" in report(summary) and "last step:" in report(summary)
    tops = [r["top_k"]["3"] for r in summary["per_fold"]]
    assert summary["top_k"]["3"]["mean"] == pytest.approx(sum(tops) / 2)
    assert all(r["top_k"]["1"] == r["accuracy"] for r in summary["per_fold"])
    assert (f"a right grasp among the best          1: {100 * summary['top_k']['1']['mean']:.1f} ± "
            f"{100 * summary['top_k']['1']['std']:.1f}  3: ") in report(summary)
    # the causes of the failures, summed over the folds from each image's own cause, in CAUSES order
    causes = [i["cause"] for r in summary["per_fold"] for i in r["per_image"] if not i["correct"]]
    assert len(causes) > 0 and None not in causes
    counts = ", ".join(f"{kind} {causes.count(kind)}" for kind in CAUSES)
    assert f"\n  failures by cause, folds summed ({len(causes)}): {counts}\n" in report(summary)
    # without a validation part the kept checkpoint is the last step: both scorings agree
    last = summary["last_step"]
    assert last["folds"] == [0, 3] and [r["per_image"] for r in last["per_fold"]] == [
        r["per_image"] for r in summary["per_fold"]]
    # where each fold trained, for cv-compare: its last.pt's record
    assert [r["machine"] for r in last["per_fold"]] == [
        torch.load(tmp_path / f"fold{f}" / "last.pt", weights_only=True)["machine"] for f in (0, 3)]
    assert last["per_fold"][0]["machine"]["threads"] == 2 and last["per_fold"][0]["machine"]["device"] == "cpu"


def unlisted_shipped_weights(path: Path) -> Path:
    """The shipped weights with their list of training images emptied: they trained on every
    demo image, so a cross-validation on the demo set from them is refused as not held out
    (``test_a_fine_tune_of_each_fold_starts_from_that_folds_model_and_no_other``); tests of
    the scoring use them so that scores are not all 0, as from random weights."""
    checkpoint = torch.load(DEFAULT_CHECKPOINT, weights_only=True)
    checkpoint["trained_on"] = []
    torch.save(checkpoint, path)
    return path


def test_the_fit_is_each_last_step_on_its_own_training_images(tmp_path):
    # from the shipped weights with lr ~0, so that the scores are not all 0 as from random weights;
    # without the re-ranker, which on the demo scenes it trained on gets them all right
    cfg = TrainConfig(split="image", folds=5, iterations=1, batch_size=2, warmup=1,
                      init=unlisted_shipped_weights(tmp_path / "init.pt"), lr=1e-12, val_fraction=0,
                      progress=False, eval_every=10, out=tmp_path / "cv", rerank=False)
    summary = cross_validate(cfg, folds=[0, 3])
    last, data, scores = summary["last_step"], open_cornell(DEMO_ROOT), []
    for fold, fit in zip([0, 3], last["fit"]["per_fold"]):
        train_ids, _, test_ids = split_ids(replace(cfg, fold=fold), data.ids)
        assert len(train_ids) == 24 and not set(train_ids) & set(test_ids)
        detector = Detector.load(tmp_path / "cv" / f"fold{fold}" / "last.pt")
        assert fit == evaluate_items(detector, cornell_items(data, train_ids)).accuracy
        scores += [fit, evaluate_items(detector, cornell_items(data, test_ids)).accuracy]
    assert 0 < min(scores) and len(set(scores)) > 1  # scores that tell the images apart
    assert last["fit"]["mean"] == pytest.approx(sum(last["fit"]["per_fold"]) / 2)
    assert "plain" not in summary  # no re-ranker: the last step is the paper's order
    with pytest.raises(ValueError, match=r"^A did not score the last step in the paper's order \(no re-ranker\) "
                                         r"\(a run without a re-ranker, or scored by an older grasp-viz: run its "
                                         r"grasp-viz cv command again"):
        pair_folds(summary, summary, "plain")
    assert (f"last step on its own training images: top-1 {100 * last['fit']['mean']:.1f} ± "
            f"{100 * last['fit']['std']:.1f} (per fold") in report(summary)


def test_the_last_step_and_the_ema_are_scored_on_the_validation_part_per_image(tmp_path):
    cfg = TrainConfig(split="image", folds=5, iterations=1, batch_size=2, warmup=1,
                      init=unlisted_shipped_weights(tmp_path / "init.pt"), lr=1e-12, val_fraction=0.2,
                      progress=False, eval_every=10, out=tmp_path / "cv", ema=0.5, rerank=False)
    summary = cross_validate(cfg, folds=[2])  # (no re-ranker: it gets all 5 right, see above)
    _, val_ids, test_ids = split_ids(replace(cfg, fold=2), open_cornell(DEMO_ROOT).ids)
    assert len(val_ids) == 5 and not set(val_ids) & set(test_ids)
    expected = evaluate_items(Detector.load(tmp_path / "cv" / "fold2" / "last.pt"),
                              cornell_items(open_cornell(DEMO_ROOT), val_ids)).to_json()
    last, ema = summary["last_step"]["per_fold"][0], summary["ema"]["per_fold"][0]
    assert last["validation"] == expected and [i["id"] for i in expected["per_image"]] == val_ids
    assert [i["id"] for i in ema["validation"]["per_image"]] == val_ids
    assert "validation" not in summary["per_fold"][0]  # best.pt was chosen on them
    right = sum(i["correct"] for i in expected["per_image"])
    assert 0 < right < 5  # scores that tell the images apart (the shipped model misses pcd0009 among them)
    assert report(summary).endswith(f"last step on the validation parts: {right} of 5 images (per fold {right} of 5)")
    # a summary written before they were scored gets them from the same command, without training
    old = json.loads((tmp_path / "cv" / "summary.json").read_text())
    del old["last_step"]["per_fold"][0]["validation"]
    (tmp_path / "cv" / "summary.json").write_text(json.dumps(old))
    stamp = (tmp_path / "cv" / "fold2" / "last.pt").stat().st_mtime_ns
    assert cross_validate(cfg, folds=[2])["last_step"]["per_fold"][0]["validation"] == expected
    assert (tmp_path / "cv" / "fold2" / "last.pt").stat().st_mtime_ns == stamp


def test_cross_validation_scores_the_weight_average_too(tmp_path):
    cfg = TrainConfig(rerank=False, split="object", folds=5, iterations=2, batch_size=2, warmup=1, pretrained=None,
                      val_fraction=0, progress=False, eval_every=10, out=tmp_path, ema=1e-12)
    summary = cross_validate(cfg, folds=[1])
    # decay ~0: the average is the last weights, so it scores exactly as the last step
    assert [r["per_image"] for r in summary["ema"]["per_fold"]] == [r["per_image"] for r in summary["last_step"]["per_fold"]]
    assert "weight average (EMA):" in report(summary)


def test_a_second_call_scores_finished_folds_resumes_cut_ones_and_refuses_other_settings(tmp_path, monkeypatch):
    cfg = TrainConfig(rerank=False, split="image", folds=5, iterations=4, batch_size=2, warmup=1, pretrained=None,
                      val_fraction=0.2, progress=False, eval_every=2, out=tmp_path)
    first = cross_validate(cfg, folds=[0])
    calls = []

    def dies_in_step_3(*args):  # fold 1 is cut after its step-2 checkpoint
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return fcgn_loss(*args)

    monkeypatch.setattr("grasp_viz.train.fcgn_loss", dies_in_step_3)
    with pytest.raises(KeyboardInterrupt):
        cross_validate(cfg, folds=[0, 1])  # fold 0 is not retrained: its 3rd loss is fold 1's
    assert json.loads((tmp_path / "summary.json").read_text())["folds"] == [0]  # fold 0's result kept
    monkeypatch.undo()
    stamp = (tmp_path / "fold0" / "last.pt").stat().st_mtime_ns
    again = cross_validate(cfg, folds=[0, 1])
    assert (tmp_path / "fold0" / "last.pt").stat().st_mtime_ns == stamp  # scored, not retrained
    assert again["per_fold"][0] == first["per_fold"][0] and again["folds"] == [0, 1]
    resumed = torch.load(tmp_path / "fold1" / "last.pt", weights_only=True)
    assert resumed["step"] == 4 and [h["step"] for h in resumed["history"]] == [1, 2, 3, 4]
    with pytest.raises(ValueError, match=rf"^{tmp_path}/fold0/last.pt is a run with other settings "
                                         r"\(lr 0.0003 there, 0.001 here\): give another --out$"):
        cross_validate(replace(cfg, lr=1e-3), folds=[0])
    # the same folder named another way is the same run: scored, not refused or retrained
    assert cross_validate(replace(cfg, dataset=Path(os.path.relpath(DEMO_ROOT))), folds=[0])["per_fold"][0] == \
        first["per_fold"][0]
    assert (tmp_path / "fold0" / "last.pt").stat().st_mtime_ns == stamp
    # a run saved before an option existed is that option's default run: kept, not refused
    old = torch.load(tmp_path / "fold0" / "last.pt", weights_only=True)
    del old["config"]["cell_positives"]
    torch.save(old, tmp_path / "fold0" / "last.pt")
    assert cross_validate(cfg, folds=[0])["per_fold"][0] == first["per_fold"][0]
    with pytest.raises(ValueError, match=r"\(cell_positives 0.0 there, 4.0 here\)"):
        cross_validate(replace(cfg, cell_positives=4.0), folds=[0])


def test_a_call_on_some_folds_adds_them_to_the_summary_of_the_others(tmp_path):
    # `cv --only 3 4` into a run that has folds 0-2 rewrote the summary with folds 3-4 alone
    cfg = TrainConfig(split="image", folds=5, iterations=1, batch_size=2, warmup=1, pretrained=None,
                      val_fraction=0, progress=False, eval_every=10, out=tmp_path, ema=0.5)
    first, second = cross_validate(cfg, folds=[3]), cross_validate(cfg, folds=[1])
    assert second["folds"] == [1, 3] and second["last_step"]["folds"] == [1, 3] and second["ema"]["folds"] == [1, 3]
    assert second["per_fold"][1] == first["per_fold"][0]
    assert second["last_step"]["fit"]["per_fold"][1] == first["last_step"]["fit"]["per_fold"][0]
    # and the paper's order (each training fitted a re-ranker) of the fold carried over
    assert second["plain"]["folds"] == [1, 3] and second["plain"]["per_fold"][1] == first["plain"]["per_fold"][0]
    per = [r["table_i_jaccard_at_30deg"]["0.25"] for r in second["per_fold"]]
    assert second["table_i_jaccard_at_30deg"]["0.25"]["mean"] == pytest.approx(sum(per) / 2)
    assert json.loads((tmp_path / "summary.json").read_text()) == second
    assert report(second).startswith("image-wise, folds [1, 3]")
    # a fold rescored replaces its entry, not doubles it
    assert cross_validate(cfg, folds=[3])["folds"] == [1, 3]
    # another setting is refused up front, before a fold is trained, naming the earlier fold's run
    with pytest.raises(ValueError, match=rf"^{tmp_path}/fold1/last.pt is a run with other settings \(lr "):
        cross_validate(replace(cfg, lr=1e-3), folds=[4])
    assert not (tmp_path / "fold4").exists()
    # a fold whose run was deleted leaves the summary
    shutil.rmtree(tmp_path / "fold1")
    assert cross_validate(cfg, folds=[3])["folds"] == [3]


def test_a_start_that_trained_on_a_test_image_is_refused_by_its_pixels(tmp_path):
    data = open_cornell(DEMO_ROOT)
    cfg = TrainConfig(split="image", folds=5, fold=3)
    test = cornell_items(data, split_ids(cfg, data.ids)[2])
    checkpoint = torch.load(DEFAULT_CHECKPOINT, weights_only=True)
    for listed, refused in (([], None), ([image_hash(test[4].image)], "trained on 1 of fold 3's 6 test images"),
                            (None, "does not list the images it trained on")):
        if listed is None:
            del checkpoint["trained_on"]
        else:
            checkpoint["trained_on"] = listed
        torch.save(checkpoint, tmp_path / "start.pt")
        if refused is None:
            held_out(tmp_path / "start.pt", test, 3)
        else:
            with pytest.raises(ValueError, match=f"^{tmp_path}/start.pt {refused}"):
                held_out(tmp_path / "start.pt", test, 3)


def test_a_fine_tune_of_each_fold_starts_from_that_folds_model_and_no_other(tmp_path):
    cfg = TrainConfig(rerank=False, split="image", folds=5, iterations=1, batch_size=2, warmup=1, pretrained=None,
                      val_fraction=0, progress=False, eval_every=10, out=tmp_path / "first")
    cross_validate(cfg, folds=[0, 2])
    fine = replace(cfg, lr=1e-12, out=tmp_path / "fine")  # lr ~0: each fold's weights stay its start's
    summary = cross_validate(fine, folds=[0, 2], init_folds=tmp_path / "first")
    assert summary["folds"] == [0, 2]
    for fold in (0, 2):
        start = torch.load(tmp_path / "first" / f"fold{fold}" / "last.pt", weights_only=True)
        tuned = torch.load(tmp_path / "fine" / f"fold{fold}" / "last.pt", weights_only=True)
        assert tuned["config"]["init"] == str(tmp_path / "first" / f"fold{fold}" / "last.pt")
        assert tuned["ids"]["test"] == start["ids"]["test"] and tuned["trained_on"] == start["trained_on"]
        weight = "cls_head.weight"
        assert torch.allclose(tuned["state_dict"][weight], start["state_dict"][weight], atol=1e-6)
        assert not torch.allclose(tuned["state_dict"][weight], torch.load(
            tmp_path / "first" / f"fold{2 - fold}" / "last.pt", weights_only=True)["state_dict"][weight])
    # a second call scores them, as any cv (each fold's settings hold its own --init)
    assert cross_validate(fine, folds=[0], init_folds=tmp_path / "first")["per_fold"] == summary["per_fold"]
    # models that trained on the test fold are refused before any training, naming the file
    with pytest.raises(ValueError, match=rf"^{tmp_path}/first/fold0/last.pt trained on \d+ of fold 0's 6 test "
                                         "images: its scores would not be held out"):
        cross_validate(replace(fine, seed=1, out=tmp_path / "other"), folds=[0], init_folds=tmp_path / "first")
    with pytest.raises(ValueError, match=rf"^{DEFAULT_CHECKPOINT} trained on 6 of fold 1's 6 test images: its scores "
                                         r"would not be held out; start from a model that never saw them \(for"):
        cross_validate(replace(fine, init=DEFAULT_CHECKPOINT, out=tmp_path / "shipped"), folds=[1])
    assert not (tmp_path / "other").exists() and not (tmp_path / "shipped").exists()
    with pytest.raises(FileNotFoundError, match="first/fold1/last.pt"):  # a fold the earlier run does not have
        cross_validate(fine, folds=[1], init_folds=tmp_path / "first")
    with pytest.raises(ValueError, match="not both"):
        cross_validate(replace(fine, init=DEFAULT_CHECKPOINT), folds=[0], init_folds=tmp_path / "first")


def test_a_summary_without_per_fold_fits_is_refused_naming_it(tmp_path):
    run = write_summary(tmp_path / "run", "image", {0: {"pcd0100": True}})  # no last_step folds or fit
    cfg = TrainConfig(rerank=False, split="image", folds=5, iterations=1, batch_size=2, pretrained=None, val_fraction=0,
                      progress=False, out=run)
    with pytest.raises(ValueError, match=rf"^{run}/summary.json: written by an earlier grasp-viz"):
        cross_validate(cfg, folds=[1])
    assert not (run / "fold1").exists()


def write_summary(path, split, folds: dict[int, dict[str, bool]], ema=False, machines: dict | None = None,
                  validation: dict[int, dict[str, bool]] | None = None):
    """A summary as cross_validate writes it, reduced to what pairing reads; ``machines``:
    per fold, where it trained (an older summary has none); ``validation``: per fold, its
    validation part's images (an older summary has none)."""
    def images(c):
        return [{"id": i, "correct": ok} for i, ok in c.items()]

    per_fold = [{"fold": f, "accuracy": sum(c.values()) / len(c), "per_image": images(c)}
                | ({"machine": machines[f]} if machines else {})
                | ({"validation": {"images": len(validation[f]), "per_image": images(validation[f])}}
                   if validation else {}) for f, c in folds.items()]
    summary = {"split": split, "per_fold": per_fold, "last_step": {"per_fold": per_fold}}
    if ema:
        summary["ema"] = {"per_fold": per_fold}
    path.mkdir()
    (path / "summary.json").write_text(json.dumps(summary))
    return path


def test_two_runs_pair_image_by_image_and_pool_over_seeds(tmp_path, capsys):
    a = write_summary(tmp_path / "a", "image", {0: {"p1": True, "p2": True, "p3": False, "p4": False},
                                                 1: {"p5": True, "p6": True}, 2: {"p7": True}})
    b = write_summary(tmp_path / "b", "image", {0: {"p1": True, "p2": False, "p3": True, "p4": True},
                                                 1: {"p5": False, "p6": True}})
    pairs = pair_folds(read_summary(a), read_summary(b / "summary.json"))
    # fold 2 is only in A: left out; fold 0: B fixes p3 and p4 and breaks p2; fold 1: breaks p5
    assert [(p.fold, p.images, p.a, p.b, p.fixed, p.broken) for p in pairs] == [
        (0, 4, 0.5, 0.75, ["p3", "p4"], ["p2"]), (1, 2, 1.0, 0.5, [], ["p5"])]
    total = pooled(pairs)
    # means over folds as the 5-fold figures are: (0.5 + 1) / 2, (0.75 + 0.5) / 2; B - A per fold +0.25, -0.5
    assert total == {"folds": 2, "a": 0.75, "b": 0.625, "difference": -0.125, "difference_std": 0.375,
                     "up": 1, "down": 1, "fixed": 2, "broken": 2, "p_value": 1.0}
    # a second seed pooled with the first: 3 more broken, none fixed
    c = write_summary(tmp_path / "c", "image", {0: {"q1": True, "q2": True, "q3": True}})
    d = write_summary(tmp_path / "d", "image", {0: {"q1": False, "q2": False, "q3": False}})
    assert main(["cv-compare", str(a), str(b), str(c), str(d)]) == 0
    out = capsys.readouterr().out
    assert "  fold 0: A  50.0 %  B  75.0 %  B - A  +25.0  (fixed 2, broken 1 of 4)" in out
    assert "  1 fold: A 100.0 %  B 0.0 %  B - A -100.0 ± 0.0 points; folds up 0, down 1; fixed 0, broken 3" in out
    # 3 folds, B - A +25, -50, -100: mean -41.7; 2 fixed, 5 broken: p = 2 (1 + 7 + 21) / 128 = 0.45
    assert out.rstrip().endswith("pooled, 2 pairs, 3 folds: A 83.3 %  B 41.7 %  B - A -41.7 ± 51.4 points; "
                                 "folds up 1, down 2; fixed 2, broken 5, sign test p = 0.45")
    assert main(["cv-compare", str(c), str(d), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["pooled"]["p_value"] == pytest.approx(0.25)  # 0 of 3: 2 / 8
    assert pairs_report([("a", "b", pairs)], "kept").startswith("top-1 of kept by validation on the test folds, paired")


def test_folds_trained_on_other_machines_are_marked(tmp_path, capsys):
    avx512 = {"torch": "2.13.0", "cpu": "AVX512", "threads": 2, "device": "cpu"}
    avx2 = {**avx512, "cpu": "AVX2"}
    folds = {0: {"p1": True, "p2": False}, 1: {"p3": True}}
    a = write_summary(tmp_path / "a", "image", folds, machines={0: avx512, 1: avx512})
    b = write_summary(tmp_path / "b", "image", folds, machines={0: avx2, 1: avx512})
    old = write_summary(tmp_path / "old", "image", folds)  # an older grasp-viz's: it does not say
    assert [p.same_machine for p in pair_folds(read_summary(a), read_summary(b))] == [False, True]
    assert [p.same_machine for p in pair_folds(read_summary(a), read_summary(old))] == [None, None]
    assert main(["cv-compare", str(a), str(b)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[3].endswith("(fixed 0, broken 0 of 2)  trained on other machines")
    assert lines[4].endswith("(fixed 0, broken 0 of 1)")
    assert lines[-1].startswith("folds trained on other machines (torch, CPU kernels, threads, device or processes)")
    assert main(["cv-compare", str(a), str(old)]) == 0
    assert "machines" not in capsys.readouterr().out


def test_runs_pair_on_their_validation_parts_for_a_rule_that_chooses_between_them(tmp_path, capsys):
    test = {0: {"t1": True, "t2": False}, 1: {"t3": True}}  # the test folds: the same in both runs
    a = write_summary(tmp_path / "a", "image", test, validation={0: {"v1": True, "v2": False, "v3": False},
                                                                  1: {"v4": True, "v5": True}})
    b = write_summary(tmp_path / "b", "image", test, validation={0: {"v1": True, "v2": True, "v3": True},
                                                                  1: {"v4": False, "v5": True}})
    pairs = pair_folds(read_summary(a), read_summary(b), part="validation")
    # fold 0: B fixes v2 and v3; fold 1: B breaks v4; on the test folds nothing moves
    assert [(p.fold, p.images, p.a, p.b, p.fixed, p.broken) for p in pairs] == [
        (0, 3, pytest.approx(1 / 3), 1.0, ["v2", "v3"], []), (1, 2, 1.0, 0.5, [], ["v4"])]
    assert [(p.fixed, p.broken) for p in pair_folds(read_summary(a), read_summary(b))] == [([], []), ([], [])]
    assert main(["cv-compare", str(a), str(b), "--part", "validation"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("top-1 of the last step on the validation parts, paired image by image\n")
    assert "fixed 2, broken 1, sign test p = 1.00" in out  # 3 discordant: 2 (1 + 3) / 8
    assert main(["cv-compare", str(a), str(b), "--part", "validation", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["part"] == "validation"
    with pytest.raises(ValueError, match=r"^the checkpoint kept by validation was chosen on the validation parts"):
        pair_folds(read_summary(a), read_summary(b), "kept", part="validation")
    old = write_summary(tmp_path / "old", "image", test)
    assert main(["cv-compare", str(a), str(old), "--part", "validation"]) == 2
    assert capsys.readouterr().err.startswith(f"grasp-viz cv-compare: error: {old} has no per-image validation "
                                              "results (a run without a validation part, or written by an older")
    other = write_summary(tmp_path / "other", "image", test, validation={0: {"v9": True}, 1: {"v4": True, "v5": True}})
    with pytest.raises(ValueError, match=r"^fold 0: A and B scored other validation images \(3 and 1 not in"):
        pair_folds(read_summary(a), read_summary(other), part="validation")


def test_pairing_refuses_runs_that_are_not_the_same_folds(tmp_path, capsys):
    a = write_summary(tmp_path / "a", "image", {0: {"p1": True, "p2": False}})
    with pytest.raises(ValueError, match=r"^A is image-wise and B object-wise: not the same folds$"):
        pair_folds(read_summary(a), read_summary(write_summary(tmp_path / "b", "object", {0: {"p1": True}})))
    with pytest.raises(ValueError, match=r"^fold 0: A and B scored other test images \(1 and 1 not in the other\)"):
        pair_folds(read_summary(a), read_summary(write_summary(tmp_path / "c", "image", {0: {"p1": True, "p9": True}})))
    with pytest.raises(ValueError, match=r"^A scored folds \[0\] and B folds \[3\]: none in common$"):
        pair_folds(read_summary(a), read_summary(write_summary(tmp_path / "d", "image", {3: {"p1": True}})))
    with pytest.raises(ValueError, match=r"^B did not score the weight average \(EMA\)"):
        pair_folds(read_summary(write_summary(tmp_path / "e", "image", {0: {"p1": True}}, ema=True)),
                   read_summary(a), "ema")
    bad = tmp_path / "bad.json"
    bad.write_text('{"split": "image",\n "per_fold": [,]}\n')
    assert main(["cv-compare", str(a), str(bad)]) == 2
    assert capsys.readouterr().err == f"grasp-viz cv-compare: error: {bad}: line 2: not JSON (Expecting value)\n"
    assert main(["cv-compare", str(a), str(tmp_path / "missing")]) == 2
    assert f"error: {tmp_path / 'missing'}: No such file or directory" in capsys.readouterr().err
    assert main(["cv-compare", str(a)]) == 2
    assert capsys.readouterr().err == "grasp-viz cv-compare: error: give runs in pairs, A B [A B ...]: 1 given\n"
    broken = json.loads((a / "summary.json").read_text())
    del broken["last_step"]["per_fold"][0]["per_image"][0]["correct"]
    (tmp_path / "edited.json").write_text(json.dumps(broken))
    assert main(["cv-compare", str(a), str(tmp_path / "edited.json")]) == 2
    assert capsys.readouterr().err == (f"grasp-viz cv-compare: error: {tmp_path / 'edited.json'} is not a grasp-viz cv "
                                       "summary: its folds' per-image results are malformed (KeyError: 'correct')\n")
    (tmp_path / "list.json").write_text("[]")
    with pytest.raises(ValueError, match="list.json: not a grasp-viz cv summary"):
        read_summary(tmp_path / "list.json")


def test_the_reranker_and_verifier_are_measured_per_fold_against_the_plain_top1(tmp_path, capsys):
    cfg = TrainConfig(split="image", folds=5, iterations=1, batch_size=2, warmup=1,
                      init=unlisted_shipped_weights(tmp_path / "init.pt"), lr=1e-12, val_fraction=0.2,
                      progress=False, eval_every=10, out=tmp_path / "cv")
    cv = cross_validate(cfg, folds=[1, 4])  # each fold's training fitted its re-ranker and verifier into last.pt
    capsys.readouterr()  # what cv printed
    # cv-rerank: measure_reranker, written to RUN/rerank.json and printed (a fit of the verifier
    # per fold is most of this test's minutes: the summary is read back, not measured twice)
    assert main(["cv-rerank", str(tmp_path / "cv"), "--dataset", str(DEMO_ROOT)]) == 0
    summary = json.loads((tmp_path / "cv" / "rerank.json").read_text())
    printed = capsys.readouterr().out
    assert [f["fold"] for f in summary["folds"]] == [1, 4]
    data = open_cornell(DEMO_ROOT)
    for fold, last in zip(summary["folds"], cv["last_step"]["per_fold"]):
        path = tmp_path / "cv" / f"fold{fold['fold']}" / "last.pt"
        assert fold["weights"] == Detector.load(path).reranker.to_json()  # the fit training made, anew
        # the verified top-1 is the one cv scored with the checkpoint (the same fits, anew) ...
        assert fold["test"]["verified"] == sum(i["correct"] for i in last["per_image"])
        assert fold["validation"]["verified"] == sum(i["correct"] for i in last["validation"]["per_image"])
        # ... the re-ranked one that of the checkpoint without its verifier ...
        unverified = replace(Detector.load(path), verifier=None)
        ids = [i["id"] for i in last["per_image"]]
        assert fold["test"]["reranked"] == round(evaluate_items(unverified, cornell_items(data, ids)).accuracy * len(ids))
        # ... and the plain one that of the checkpoint without either
        plain = Detector.load(path, rerank=False)
        for part, ids in (("test", [i["id"] for i in last["per_image"]]),
                          ("validation", [i["id"] for i in last["validation"]["per_image"]])):
            assert fold[part]["plain"] == round(evaluate_items(plain, cornell_items(data, ids)).accuracy * len(ids))
            p = fold[part]
            assert p["reranked"] - p["plain"] == len(p["fixed"]) - len(p["broken"])
            assert p["verified"] - p["reranked"] == len(p["verifier_fixed"]) - len(p["verifier_broken"])
        assert set(fold["test"]["fixed"]) <= {i["id"] for i in last["per_image"] if i["correct"]}
    tested = summary["test"]
    assert tested["images"] == 12 and tested["p"] == sign_test(tested["fixed"], tested["broken"])
    assert tested["verifier_p"] == sign_test(tested["verifier_fixed"], tested["verifier_broken"])
    # the mean over folds, as cv's summary gives it: the verified mean is cv's last-step accuracy
    # (the checkpoints' own re-rankers and verifiers are the same fits)
    assert tested["verified_top1"]["mean"] == pytest.approx(cv["last_step"]["table_i_jaccard_at_30deg"]["0.25"]["mean"])
    # cv scores the last step in the paper's order too, image by image: the checkpoint without its
    # re-ranker, cv-rerank's plain counts
    assert cv["plain"]["folds"] == [1, 4]
    moved = 0
    for fold, last, plain in zip(summary["folds"], cv["last_step"]["per_fold"], cv["plain"]["per_fold"]):
        network = Detector.load(tmp_path / "cv" / f"fold{fold['fold']}" / "last.pt", rerank=False)
        for scored, counts in ((plain, fold["test"]), (plain["validation"], fold["validation"])):
            items = cornell_items(data, [i["id"] for i in scored["per_image"]])
            assert scored["per_image"] == evaluate_items(network, items).to_json()["per_image"]
            assert sum(i["correct"] for i in scored["per_image"]) == counts["plain"]
        moved += sum(i["top1"] != j["top1"] for i, j in zip(last["per_image"], plain["per_image"]))
    assert moved  # the re-ranker picked another top-1 on some test images: two scorings, not one twice
    paired = pair_folds(cv, cv, "plain")  # what cv-compare --checkpoint plain pairs
    assert [p.a for p in paired] == [f["test"]["plain"] / f["test"]["images"] for f in summary["folds"]]
    assert "last step in the paper's order (no re-ranker):" in report(cv)
    assert printed.splitlines()[0].startswith(f"fold 1: test {summary['folds'][0]['test']['plain']} -> ")
    assert (f"test, 2 folds: top-1 {100 * tested['plain_top1']['mean']:.1f} -> "
            f"{100 * tested['reranked_top1']['mean']:.1f} ± ") in printed
    assert f"sign test p = {tested['p']:.2f}" in printed
    assert (f"test, the verifier: top-1 {100 * tested['verified_top1']['mean']:.1f} ± "
            f"{100 * tested['verified_top1']['std']:.1f} %") in printed
    # two runs (here the same one twice): each reported, then every fold of both pooled; --pick 3
    # alone (the shipped pick, one net, no weight) is a lever that is the verified top-1 itself
    assert main(["cv-rerank", str(tmp_path / "cv"), str(tmp_path / "cv"), "--dataset", str(DEMO_ROOT),
                 "--pick", "3"]) == 0
    printed = capsys.readouterr().out
    assert "the lever (the verifier, among the 3 best): " in printed.split("pooled over 2 runs:")[1]
    shipped = json.loads((tmp_path / "cv" / "rerank.json").read_text())
    for fold in shipped["folds"]:
        assert all(fold[part]["lever"] == fold[part]["verified"] and not fold[part]["lever_fixed"]
                   and not fold[part]["lever_broken"] for part in ("test", "validation"))
    assert printed.count(f"{tmp_path / 'cv'}:\n") == 2
    assert "pooled over 2 runs:\nplain -> re-ranked -> verified; fixed and broken: re-ranked against plain\ntest, 4 folds: " in printed
    assert (f"validation, 4 folds: top-1 {100 * summary['validation']['plain_top1']['mean']:.1f} -> "
            f"{100 * summary['validation']['reranked_top1']['mean']:.1f}") in printed
    pooled = reranker_pooled([summary, summary])["test"]
    assert (pooled["fixed"], pooled["broken"], pooled["images"]) == (2 * tested["fixed"], 2 * tested["broken"], 24)
    assert pooled["p"] == sign_test(2 * tested["fixed"], 2 * tested["broken"])
    assert main(["cv-rerank", str(tmp_path), "--dataset", str(DEMO_ROOT)]) == 2
    assert "holds no fold<F>/last.pt" in capsys.readouterr().err
    # a lever of the verifier's pick, paired with the verified top-1 on the same fits: with
    # --pick 1 the verifier has nothing to pick from, so the lever's top-1 is the re-ranked one,
    # whatever its second net (here started from a fit on two crops) and the re-ranker's weight
    crops = tmp_path / "crops"
    (crops / "Images").mkdir(parents=True)
    (crops / "Annotations").mkdir()
    for n, image in enumerate(cornell_items(data, data.ids[:2])):
        small = cv2.resize(image.image, (224, 224))[..., ::-1]  # BGR for cv2
        cv2.imwrite(str(crops / "Images" / f"pcd0{n}r_preprocessed_1.png"), small)
        (crops / "Annotations" / f"pcd0{n}r_preprocessed_1.txt").write_text("10 90 100 130 115\n4 20 30 50 40\n")
    assert main(["cv-rerank", str(tmp_path / "cv"), "--dataset", str(DEMO_ROOT), "--pick", "1",
                 "--rerank-weight", "0.5", "--verifier-crops", str(crops)]) == 0
    printed, levered = capsys.readouterr().out, json.loads((tmp_path / "cv" / "rerank.json").read_text())
    lever = ("the mean of the verifier and one started from the crops' fit, among the 1 best, "
             "plus 0.5 x the re-ranker's logit")
    assert levered["lever"] == lever
    for fold, before in zip(levered["folds"], summary["folds"]):
        for part in ("test", "validation"):
            p = fold[part]
            assert {k: p[k] for k in before[part]} == before[part]  # the shipped rule's counts as without a lever
            assert p["lever"] == p["reranked"]
            assert p["lever"] - p["verified"] == len(p["lever_fixed"]) - len(p["lever_broken"])
            assert (p["lever_fixed"], p["lever_broken"]) == (p["verifier_broken"], p["verifier_fixed"])
    t = levered["test"]
    assert t["lever_p"] == sign_test(t["lever_fixed"], t["lever_broken"])
    assert (f"test, the lever ({lever}): {t['lever']} of 12, top-1 {100 * t['lever_top1']['mean']:.1f} ± "
            f"{100 * t['lever_top1']['std']:.1f} %") in printed
    for bad, message in ((["--pick", "0"], "expected a whole number of at least 1, got '0'"),
                         (["--rerank-weight", "nan"], "expected a finite number, got 'nan'")):
        with pytest.raises(SystemExit):
            main(["cv-rerank", str(tmp_path / "cv"), "--dataset", str(DEMO_ROOT), *bad])
        assert message in capsys.readouterr().err


def test_each_order_cv_rerank_pairs_takes_its_top1_as_its_rule_says():
    # 12 candidates by score 0..11, boxes 10, 30, 20, 40, 50, 60 ... px wide; a re-ranker that keeps
    # the plain order (its one weight: -1 on the rank) and a stand-in net that likes wide boxes
    widths = [10, 30, 20, 40, 50] + list(range(60, 130, 10))
    grasps = np.array([[128.0, 128.0, w, 10.0, 0.0] for w in widths])
    prediction = Prediction(grasps, np.linspace(0.9, 0.3, 12), grasps, np.zeros((12, 5)), np.ones(12, bool), (1, 1))
    weights = np.zeros(len(FEATURES))
    weights[FEATURES.index("rank")] = -1.0
    reranker = Reranker(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), weights)
    ramp = np.zeros((256, 256, 3), np.uint8)

    def widest(x):
        return x[:, 3].mean((1, 2))

    def narrowest(x):
        return -widest(x)

    assert top1s(prediction, ramp, reranker, [widest]) == {"plain": 0, "reranked": 0, "verified": 1}  # the widest of 3
    assert top1s(prediction, ramp, reranker, []) == {"plain": 0, "reranked": 0, "verified": 0}  # no net: re-ranked
    assert top1s(prediction, ramp, reranker, [widest], VerifierLever(pick=5))["lever"] == 4  # the widest of 5
    assert top1s(prediction, ramp, reranker, [widest], VerifierLever(pick=1))["lever"] == 0  # nothing to pick
    # the re-ranker's logits (-rank: 0, -1, -2 ...) at weight 1 outweigh the net's differences (under 0.05) ...
    assert top1s(prediction, ramp, reranker, [widest], VerifierLever(pick=5, weight=1.0))["lever"] == 0
    # ... and two nets that cancel keep the order; the lever's other nets never change "verified"
    both = top1s(prediction, ramp, reranker, [widest, narrowest], VerifierLever(pick=5))
    assert both == {"plain": 0, "reranked": 0, "verified": 1, "lever": 0}


def test_a_parts_counts_pair_each_order_with_the_one_before_it():
    right = {"a": dict(plain=False, reranked=True, verified=True, lever=False),
             "b": dict(plain=True, reranked=False, verified=True, lever=True),
             "c": dict(plain=True, reranked=True, verified=False, lever=True)}
    part = part_counts(right, levered=True)
    assert part == {"images": 3, "plain": 2, "reranked": 2, "verified": 2, "lever": 2,
                    "fixed": ["a"], "broken": ["b"], "verifier_fixed": ["b"], "verifier_broken": ["c"],
                    "lever_fixed": ["c"], "lever_broken": ["a"]}
    assert "lever" not in part_counts(right) and "lever_fixed" not in part_counts(right)


def test_folds_add_up_per_image_and_average_per_fold():
    parts = [{"images": 20, "plain": 15, "reranked": 18, "verified": 19, "fixed": ["a", "b", "c"], "broken": [],
              "verifier_fixed": ["e"], "verifier_broken": []},
             {"images": 10, "plain": 9, "reranked": 8, "verified": 8, "fixed": [], "broken": ["d"],
              "verifier_fixed": ["f"], "verifier_broken": ["g"]}]
    t = reranker_total(parts)
    assert (t["images"], t["plain"], t["reranked"], t["fixed"], t["broken"]) == (30, 24, 26, 3, 1)
    assert (t["verified"], t["verifier_fixed"], t["verifier_broken"], t["verifier_p"]) == (27, 2, 1, 1.0)
    assert t["verifier_change"] == pytest.approx({"mean": 0.025, "std": 0.025})  # +5 and 0 points
    assert t["p"] == 0.625  # 2 * (1 + 4) / 16
    assert t["plain_top1"] == pytest.approx({"mean": 0.825, "std": 0.075})  # 75 and 90 %
    assert t["reranked_top1"] == pytest.approx({"mean": 0.85, "std": 0.05})  # 90 and 80 %
    assert t["change"] == pytest.approx({"mean": 0.025, "std": 0.125})  # +15 and -10 points
