import json
import os
import pickle
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from grasp_viz.anchors import AnchorConfig
from grasp_viz.cli import main
from grasp_viz.cornell import open_cornell
from grasp_viz.data import cornell_items
from grasp_viz.detector import DEFAULT_CHECKPOINT, Detector, checkpoint_dict
from grasp_viz.evaluate import evaluate_items
from grasp_viz.geometry import grasps_to_corners
from grasp_viz.network import FCGN
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.rerank import FEATURES, Reranker


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "untrained.pt"
    torch.save(checkpoint_dict(FCGN("mobilenet_v2"), AnchorConfig()), path)
    return path


def test_help_lists_the_subcommands():
    out = subprocess.run([sys.executable, "-m", "grasp_viz.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for command in ("data", "train", "eval", "predict"):
        assert command in out.stdout


def test_data_summary_of_real_cornell(cornell_root, capsys):
    assert main(["data", str(cornell_root)]) == 0
    out = capsys.readouterr().out
    assert "images: 100 (0 skipped)" in out
    assert "positive rectangles: 476 (473 valid, 3 dropped for NaN corners)" in out
    assert "negative rectangles: 292 (292 valid, 0 dropped" in out
    assert "pcd0154cneg.txt" in out and "pcd0132cpos.txt:9" in out


def test_data_on_a_malformed_file_names_file_and_line_without_traceback(tmp_path):
    (tmp_path / "pcd0001cpos.txt").write_text("1 1\n9 1\n9 x\n1 5\n")
    from PIL import Image

    Image.new("RGB", (32, 24)).save(tmp_path / "pcd0001r.png")
    out = subprocess.run([sys.executable, "-m", "grasp_viz.cli", "data", str(tmp_path)],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert f"{tmp_path / 'pcd0001cpos.txt'}:3:" in out.stderr and "Traceback" not in out.stderr
    lenient = subprocess.run([sys.executable, "-m", "grasp_viz.cli", "data", str(tmp_path), "--lenient"],
                             capture_output=True, text=True)
    assert lenient.returncode == 0 and "images: 0 (1 skipped)" in lenient.stdout


def test_predict_json_schema_and_corner_order(checkpoint, tmp_path, capsys):
    out_file = tmp_path / "pred.json"
    assert main(["predict", str(DEMO_ROOT / "pcd0000r.png"), str(DEMO_ROOT), "--checkpoint", str(checkpoint),
                 "--output", str(out_file), "--top", "5"]) == 0
    result = json.loads(out_file.read_text())
    assert len(result["images"]) == 31 and result["images"][0]["image"] == "pcd0000r.png"
    grasps = result["images"][0]["grasps"]
    assert len(grasps) == 5
    scores = [g["score"] for g in grasps]
    assert scores == sorted(scores, reverse=True)
    g = grasps[0]
    corners = grasps_to_corners(np.array([g["x"], g["y"], g["w"], g["h"], g["theta"]]))
    np.testing.assert_allclose(g["corners"], corners, atol=1e-6)
    # original-image pixels: the centre crop sits at x in [160, 480), y in [80, 400)
    assert 160 <= g["x"] <= 480 and 80 <= g["y"] <= 400


def test_predict_tta_ranks_the_plain_candidates_by_the_views_vote(checkpoint, tmp_path):
    from grasp_viz.cornell import open_cornell
    from grasp_viz.detector import Detector

    image = DEMO_ROOT / "pcd0000r.png"
    for flag, tta in (([], False), (["--tta"], True)):
        out_file = tmp_path / f"{tta}.json"
        assert main(["predict", str(image), "--checkpoint", str(checkpoint), "--top", "0", "--output", str(out_file),
                     *flag]) == 0
        grasps = json.loads(out_file.read_text())["images"][0]["grasps"]
        expected = Detector.load(checkpoint, tta=tta).predict(open_cornell(DEMO_ROOT).load_image("pcd0000"))
        inside = expected.order()[expected.inside[expected.order()]]
        np.testing.assert_allclose([g["score"] for g in grasps], expected.scores[inside], atol=1e-9)
        np.testing.assert_allclose([g["x"] for g in grasps], expected.grasps[inside, 0], atol=1e-9)
    plain, voted = (json.loads((tmp_path / f"{t}.json").read_text())["images"][0]["grasps"] for t in (False, True))
    assert sorted(g["x"] for g in plain) == sorted(g["x"] for g in voted)  # the same candidates
    assert [g["score"] for g in plain] != [g["score"] for g in voted]  # scored otherwise

def test_eval_prints_the_tables_and_json(checkpoint, capsys):
    assert main(["eval", "--checkpoint", str(checkpoint), "--fold", "0", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["images"] == 6
    assert set(result["table_i_jaccard_at_30deg"]) == {"0.20", "0.25", "0.30", "0.35"}
    assert set(result["table_ii_angle_at_25pct"]) == {"30", "25", "20", "15", "10"}
    assert len(result["failures"]) == round(6 * (1 - result["accuracy"]))
    assert main(["eval", "--checkpoint", str(checkpoint), "--fold", "0"]) == 0
    assert "Table I" in capsys.readouterr().out


def test_eval_and_predict_apply_the_checkpoints_reranker_unless_told_not_to(tmp_path, capsys):
    weights = np.zeros(len(FEATURES))
    weights[FEATURES.index("rank")] = 1.0  # the 10th best by score first: a bad re-ranker, told apart
    saved = torch.load(DEFAULT_CHECKPOINT, weights_only=True)
    saved["reranker"] = Reranker(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), weights).to_json()
    del saved["verifier"]  # the re-ranker alone (the verifier would mend its picks; tests/test_detector.py)
    path = tmp_path / "reranked.pt"
    torch.save(saved, path)
    image = open_cornell(DEMO_ROOT).load_image("pcd0000")
    accuracies = []
    for flags, detector in (([], Detector.load(path)), (["--no-rerank"], Detector.load(path, rerank=False))):
        assert main(["predict", str(DEMO_ROOT / "pcd0000r.png"), "--checkpoint", str(path), "--top", "1", *flags]) == 0
        (first,) = json.loads(capsys.readouterr().out)["images"][0]["grasps"]
        assert [first[k] for k in "xywh"] + [first["theta"]] == pytest.approx(detector.predict(image).top1().tolist())
        assert main(["eval", "--checkpoint", str(path), "--fold", "0", "--json", *flags]) == 0
        out = capsys.readouterr()
        items = cornell_items(open_cornell(DEMO_ROOT), [i["id"] for i in json.loads(out.out)["per_image"]])
        accuracies.append(json.loads(out.out)["accuracy"])
        assert accuracies[-1] == evaluate_items(detector, items).accuracy
        assert ("its re-ranker orders each image's 10 best candidates" in out.err) == (not flags)
    assert accuracies[0] < accuracies[1]


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    assert main(["predict", str(DEMO_ROOT), "--checkpoint", str(tmp_path / "nope.pt")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def test_data_writes_split_files(tmp_path, capsys):
    from grasp_viz.splits import read_split

    assert main(["data", str(DEMO_ROOT), "--splits", str(tmp_path / "splits"), "--name", "d"]) == 0
    image = read_split(tmp_path / "splits" / "d-image-5fold-seed0.txt")
    objects = read_split(tmp_path / "splits" / "d-object-5fold-seed0.txt")
    assert sorted(i for f in image for i in f) == sorted(i for f in objects for i in f) and len(image) == 5
    assert "wrote" in capsys.readouterr().out


def cli(*args, timeout=120):
    """``grasp-viz ARGS`` in a child process: a hang fails the test (TimeoutExpired) instead
    of blocking the suite."""
    return subprocess.run([sys.executable, "-m", "grasp_viz.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


def error_lines(stderr):
    """stderr without the expected warning of a training from scratch."""
    return [line for line in stderr.splitlines() if "training from scratch" not in line]


PIPE_RUNS = {  # a named pipe as an image of the dataset, or as the checkpoint
    "data": lambda root, ckpt, out: ["data", root],
    "eval": lambda root, ckpt, out: ["eval", "--dataset", root, "--checkpoint", ckpt],
    "predict": lambda root, ckpt, out: ["predict", root, "--checkpoint", ckpt],
    "serve": lambda root, ckpt, out: ["serve", "--dataset", root, "--checkpoint", ckpt],
    "train": lambda root, ckpt, out: ["train", "--dataset", root, "--no-pretrained", "--out", out],
    "predict --checkpoint": lambda root, ckpt, out: ["predict", DEMO_ROOT / "pcd0000r.png",
                                                     "--checkpoint", root / "fifo.pt"],
    "train --init": lambda root, ckpt, out: ["train", "--no-pretrained", "--out", out, "--init", root / "fifo.pt"],
}


@pytest.mark.parametrize("run", PIPE_RUNS)
def test_a_named_pipe_is_one_error_line_not_a_hang(run, checkpoint, tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    for suffix in ("r.png", "cpos.txt", "cneg.txt"):
        shutil.copy(DEMO_ROOT / f"pcd0000{suffix}", root / f"pcd0000{suffix}")
    shutil.copy(DEMO_ROOT / "pcd0001cpos.txt", root / "pcd0001cpos.txt")
    fifo = root / ("fifo.pt" if "--" in run else "pcd0001r.png")
    os.mkfifo(fifo)
    args = PIPE_RUNS[run](root, checkpoint, tmp_path / "run")
    out = cli(*args)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert error_lines(out.stderr) == [f"grasp-viz {args[0]}: error: {fifo}: not a regular file (a named pipe)"]


@pytest.mark.parametrize("images, split", [
    (27, []),  # the demo set less its validation part
    (0, ["--folds", "1", "--fold", "0", "--val-fraction", "0"]),  # the one fold is the test fold
])
def test_train_with_fewer_images_than_the_batch_size_is_an_error_not_a_hang(images, split, tmp_path):
    out = cli("train", "--batch-size", 64, "--no-pretrained", "--out", tmp_path / "run", *split)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert error_lines(out.stderr) == [
        f"grasp-viz train: error: {DEMO_ROOT}: {images} training images, fewer than the batch size 64"]
    assert not (tmp_path / "run" / "last.pt").exists()


class NotATensor:
    pass


def write_bad_checkpoint(kind, path, good):
    """A file that ``--checkpoint``, ``--init`` or ``--resume`` must refuse, of one kind."""
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        path.write_bytes(good.read_bytes()[:len(good.read_bytes()) // 2])
    elif kind == "random bytes":
        path.write_bytes(np.random.default_rng(0).bytes(5000))
    elif kind == "pickle":  # an object weights_only refuses to unpickle
        path.write_bytes(pickle.dumps({"state_dict": NotATensor()}))
    elif kind == "plain state dict":  # as torchvision's ImageNet files: weights, no grasp-viz keys
        torch.save(torch.nn.Linear(2, 2).state_dict(), path)
    elif kind == "NaN weights":
        checkpoint = torch.load(good, weights_only=True)
        checkpoint["state_dict"]["reg_head.weight"][0, 0] = float("nan")
        checkpoint.update(step=1, optimizer={"state": {}, "param_groups": []})  # --resume gets to the weights
        torch.save(checkpoint, path)
    elif kind == "bad re-ranker":  # a re-ranker of other features
        checkpoint = torch.load(good, weights_only=True)
        checkpoint["reranker"] = {"features": ["logit"], "mean": [0.0], "std": [1.0], "weights": [1.0]}
        checkpoint.update(step=1, optimizer={"state": {}, "param_groups": []})
        torch.save(checkpoint, path)
    return path


BAD = {"empty": "is not a grasp-viz checkpoint: the file is empty",
       "truncated": "is not a grasp-viz checkpoint: cannot load it (RuntimeError: PytorchStreamReader failed",
       "random bytes": "is not a grasp-viz checkpoint: cannot load it (UnpicklingError",
       "pickle": "is not a grasp-viz checkpoint: cannot load it (UnpicklingError",
       "plain state dict": "is not a grasp-viz checkpoint: no version, model, anchors, state_dict",
       "NaN weights": "has non-finite (NaN/inf) weights: reg_head.weight",
       "bad re-ranker": "has a re-ranker that was fitted on the features ['logit']"}


@pytest.mark.parametrize("option", ["predict --checkpoint", "train --init", "train --resume"])
@pytest.mark.parametrize("kind", BAD)
def test_a_bad_checkpoint_is_one_error_line_naming_it(kind, option, checkpoint, tmp_path, capsys):
    path = write_bad_checkpoint(kind, tmp_path / f"{kind}.pt", checkpoint)
    command, flag = option.split()
    args = [str(DEMO_ROOT / "pcd0000r.png")] if command == "predict" else [
        "--no-pretrained", "--out", str(tmp_path), "--iterations", "1", "--batch-size", "2"]  # short if accepted
    assert main([command, *args, flag, str(path)]) == 2
    out = capsys.readouterr()
    assert out.out == ""
    lines = error_lines(out.err)
    assert len(lines) == 1 and lines[0].startswith(f"grasp-viz {command}: error: {path} {BAD[kind]}"), lines


def test_resume_needs_the_optimiser_and_step_and_init_the_same_model(checkpoint, tmp_path, capsys):
    assert main(["train", "--no-pretrained", "--out", str(tmp_path), "--resume", str(checkpoint)]) == 2
    assert error_lines(capsys.readouterr().err) == [
        f"grasp-viz train: error: {checkpoint} is not a grasp-viz checkpoint to resume: no optimizer, step "
        "(a run's last.pt resumes, its best.pt does not)"]
    other = tmp_path / "k4.pt"
    torch.save(checkpoint_dict(FCGN("mobilenet_v2", k=4), AnchorConfig(angles=(0.0, 45.0, 90.0, 135.0))), other)
    assert main(["train", "--no-pretrained", "--out", str(tmp_path), "--init", str(other)]) == 2
    assert error_lines(capsys.readouterr().err) == [
        f"grasp-viz train: error: {other} holds a mobilenet_v2 FCGN with k=4; this run builds mobilenet_v2 with "
        "k=6 (--backbone, --k)"]


def test_predict_never_writes_invalid_json(tmp_path, capsys):
    # Finite but huge weights: every feature at ReLU6's 6, the regression head's sums of 1e37 of
    # them overflow float32 to inf (predict decodes in float64, where a 1e37 bias would not).
    model = FCGN("mobilenet_v2")
    torch.nn.init.constant_(model.backbone.features[-1][1].bias, 6.0)
    torch.nn.init.constant_(model.reg_head.weight, 1e37)
    path = tmp_path / "huge.pt"
    torch.save(checkpoint_dict(model, AnchorConfig()), path)
    output = tmp_path / "pred.json"
    assert main(["predict", str(DEMO_ROOT / "pcd0000r.png"), "--checkpoint", str(path), "--output", str(output)]) == 2
    assert capsys.readouterr().err == (f"grasp-viz predict: error: {path}: its predictions are not finite "
                                       "(NaN/inf); no JSON written\n")
    assert not output.exists()


def test_no_progress_leaves_stderr_to_real_messages(tmp_path, capsys):
    from grasp_viz.cli import build_parser, train_config

    assert train_config(build_parser().parse_args(["train"])).progress is True
    assert train_config(build_parser().parse_args(["train", "--no-progress"])).progress is False
    capsys.readouterr()
    assert main(["train", "--no-progress", "--no-pretrained", "--iterations", "1", "--batch-size", "2",
                 "--eval-every", "1", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert err == ("grasp-viz: no ImageNet weights (--pretrained or GRASP_VIZ_WEIGHTS): training from scratch\n")
    assert "--no-progress" in cli("train", "--help").stdout


def test_an_unwritable_output_is_one_error_line_naming_it(checkpoint, tmp_path, capsys):
    assert main(["predict", str(DEMO_ROOT / "pcd0000r.png"), "--checkpoint", str(checkpoint),
                 "--output", str(tmp_path)]) == 2  # a folder
    assert capsys.readouterr().err == f"grasp-viz predict: error: {tmp_path}: Is a directory\n"


def predictions_file(path, wrong: set[str]) -> None:
    """Each demo image's first GT as its one prediction (right), or for the ids in ``wrong`` a
    grasp at (600, 440): >= 126 px from every demo GT (they lie in the centre crop), off-object."""
    from grasp_viz.cornell import open_cornell

    images = []
    for sample in open_cornell(DEMO_ROOT):
        g = [600.0, 440, 30, 15, 0] if sample.id in wrong else sample.pos[0].tolist()
        images.append({"image": sample.image_path.name,
                       "grasps": [dict(zip(("x", "y", "w", "h", "theta", "score"), [*g, 0.9]))]})
    path.write_text(json.dumps({"images": images}))


def test_eval_prints_the_failure_causes(tmp_path, capsys):
    wrong = {f"pcd{i:04d}" for i in range(15, 30)}
    predictions_file(tmp_path / "half.json", wrong)
    assert main(["eval", "--predictions", str(tmp_path / "half.json")]) == 0
    assert ("causes: angle 0, size/offset 0, off-object 15, likely missing label 0, no prediction inside the input 0"
            in capsys.readouterr().out)
    assert main(["eval", "--predictions", str(tmp_path / "half.json"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["causes"]["off-object"] == 15 and result["per_image"][0]["cause"] is None
    assert {r["id"] for r in result["per_image"] if r["cause"] == "off-object"} == wrong


def test_eval_compare_with_a_known_difference(tmp_path, capsys):
    # A gets pcd0015-pcd0029 wrong, B none: B fixes those 15 and breaks nothing;
    # sign test 2 / 2^15.
    predictions_file(tmp_path / "half.json", {f"pcd{i:04d}" for i in range(15, 30)})
    predictions_file(tmp_path / "all.json", set())
    assert main(["eval", "--predictions", str(tmp_path / "half.json"), "--compare", str(tmp_path / "all.json"),
                 "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["images"] == 30 and result["fixed_by_b"] == [f"pcd{i:04d}" for i in range(15, 30)]
    assert result["broken_by_b"] == [] and result["both_wrong"] == []
    top = result["accuracy"]
    assert (top["a"], top["b"], top["difference"], top["p_value"]) == (0.5, 1.0, 0.5, 2 / 2 ** 15)
    assert result["table_ii_angle_at_25pct"]["10"]["fixed"] == 15
    assert main(["eval", "--predictions", str(tmp_path / "all.json"), "--compare", str(tmp_path / "half.json")]) == 0
    out = capsys.readouterr().out
    assert "B - A -50.00 points   (fixed 0, broken 15, sign test p = 6.1e-05)" in out
    assert "broken by B (15): pcd0015 pcd0016" in out


def test_eval_compare_two_checkpoints(checkpoint, tmp_path, capsys):
    # The same weights under another name: no difference at all. Against perfect predictions:
    # B fixes exactly A's failures.
    shutil.copy(checkpoint, tmp_path / "copy.pt")
    assert main(["eval", "--checkpoint", str(checkpoint), "--fold", "0", "--json"]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert main(["eval", "--checkpoint", str(checkpoint), "--fold", "0", "--compare", str(tmp_path / "copy.pt"),
                 "--json"]) == 0
    same = json.loads(capsys.readouterr().out)
    assert same["accuracy"]["a"] == same["accuracy"]["b"] == alone["accuracy"]
    assert (same["fixed_by_b"], same["broken_by_b"], same["accuracy"]["p_value"]) == ([], [], 1.0)
    assert same["both_wrong"] == alone["failures"]
    predictions_file(tmp_path / "all.json", set())
    assert main(["eval", "--checkpoint", str(checkpoint), "--fold", "0", "--compare", str(tmp_path / "all.json"),
                 "--json"]) == 0
    perfect = json.loads(capsys.readouterr().out)
    assert perfect["fixed_by_b"] == alone["failures"] and perfect["broken_by_b"] == [] and perfect["accuracy"]["b"] == 1.0


def test_bench_scale_opens_scores_and_reopens_from_the_cache(checkpoint, capsys):
    assert main(["bench", "--scale", "40", "--score-limit", "3", "--checkpoint", str(checkpoint)]) == 0
    out = capsys.readouterr().out
    assert "7. scale, 40 images" in out and "scoring" in out and "over 3" in out
    assert "network runs 0; the 40 images at those rates" in out  # the reopen read every result back
    assert "resident memory:" in out


def test_eval_scores_against_the_labels_corrected_in_the_tool(checkpoint, tmp_path, capsys):
    from grasp_viz.cornell import open_cornell
    from grasp_viz.detector import Detector
    from grasp_viz.labels import LabelStore

    assert main(["eval", "--checkpoint", str(checkpoint), "--json"]) == 0
    before = json.loads(capsys.readouterr().out)
    failed = before["failures"][0]
    dataset = open_cornell(DEMO_ROOT)
    original = (DEMO_ROOT / f"{failed}cpos.txt").read_bytes()
    top1 = Detector.load(checkpoint).predict(dataset.load_image(failed)).top1()
    LabelStore(tmp_path / "labels", dataset).add(failed, top1)  # the tool's "add label" on the top-1
    assert main(["eval", "--checkpoint", str(checkpoint), "--json", "--labels", str(tmp_path / "labels")]) == 0
    out = capsys.readouterr()
    after = json.loads(out.out)
    # that image, and only it, is now right: one more of the 30
    assert after["failures"] == [id for id in before["failures"] if id != failed]
    assert after["accuracy"] == pytest.approx(before["accuracy"] + 1 / before["images"])
    assert "(1 of 30 images changed)" in out.err
    assert (DEMO_ROOT / f"{failed}cpos.txt").read_bytes() == original  # the dataset is untouched
    # a mistyped directory is an error, not a silent score on the dataset's own labels
    assert main(["eval", "--checkpoint", str(checkpoint), "--labels", str(tmp_path / "nowhere")]) == 2
    assert "--labels" in capsys.readouterr().err


def test_a_fine_tune_of_each_fold_is_not_announced_as_a_training_from_scratch(capsys):
    from grasp_viz.cli import build_parser, train_config

    train_config(build_parser().parse_args(["cv", "--no-pretrained"]))
    assert "training from scratch" in capsys.readouterr().err
    for start in (["--init-folds", "runs/cv"], ["--init", "model.pt"]):  # they load trained weights
        train_config(build_parser().parse_args(["cv", "--no-pretrained", *start]))
        assert capsys.readouterr().err == ""
