import math
import re
from dataclasses import replace

import numpy as np
import pytest
import torch

from grasp_viz.anchors import AnchorConfig
from grasp_viz.cornell import open_cornell
from grasp_viz.detector import Detector, Prediction, checkpoint_dict, decode_outputs, read_checkpoint, tta_views, vote
from grasp_viz.network import FCGN
from grasp_viz.paths import DEMO_ROOT
from grasp_viz.rerank import FEATURES, Reranker
from grasp_viz.verify import VerifierNet, patches


def zero_delta_detector(seed=0):
    """An untrained FCGN whose regression head outputs 0: every grasp is its anchor."""
    torch.manual_seed(seed)
    model = FCGN("mobilenet_v2").eval()
    torch.nn.init.zeros_(model.reg_head.weight)
    torch.nn.init.zeros_(model.reg_head.bias)
    return Detector(model, AnchorConfig(), {})


def test_decode_outputs_of_zero_deltas_are_the_anchors():
    config = AnchorConfig()
    anchors = config.anchors((10, 10)).double().numpy()
    outputs = {"deltas": torch.zeros(2, 600, 5), "logits": torch.zeros(2, 600, 2)}  # what decode_outputs reads
    grasps, scores, deltas = decode_outputs(outputs, anchors, config.k)
    assert grasps.dtype == scores.dtype == np.float64 and (deltas == 0).all()
    np.testing.assert_array_equal(grasps[1], anchors)
    np.testing.assert_array_equal(scores, np.full((2, 600), 0.5))
    # one offset worked by hand: tx = 0.5 of the 54 px anchor, tw = log 2, t_theta = 1 bin (30 deg)
    outputs["deltas"][0, 0] = torch.tensor([0.5, 0.0, math.log(2), 0.0, 1.0])
    outputs["logits"][0, 0] = torch.tensor([0.0, math.log(3)])  # P(graspable) = 3 / (1 + 3)
    grasps, scores, _ = decode_outputs(outputs, anchors, config.k)
    # the first anchor, (16, 16, 54, 54, 75): 75 + 30 = 105 deg is -75 (mod 180)
    np.testing.assert_allclose(grasps[0, 0], [43, 16, 108, 54, -75], atol=1e-9)
    assert scores[0, 0] == pytest.approx(0.75, abs=1e-6)


def test_the_anchors_stride_is_the_networks_and_another_is_refused(tmp_path):
    # A checkpoint stores the output stride once, as its anchors' stride: 16 loads the dilated
    # network (a 20 x 20 map at 320 px, 2,400 anchors); 8 is no network's, and the error names
    # the file; a model and anchors that disagree can only be put together in code.
    path = tmp_path / "stride16.pt"
    torch.save(checkpoint_dict(FCGN("mobilenet_v2", output_stride=16), AnchorConfig(stride=16)), path)
    detector = Detector.load(path)
    assert detector.model.stride == 16 and detector.grid((320, 320)) == (20, 20)
    assert detector.predict(np.zeros((320, 320, 3), np.uint8)).grasps.shape == (20 * 20 * 6, 5)
    torch.save(checkpoint_dict(FCGN("mobilenet_v2"), AnchorConfig(stride=8)), path)
    with pytest.raises(ValueError, match=re.escape(f"{path} is not a grasp-viz checkpoint: bad model or anchors "
                                                   "(output stride 8: one of 32, 16 px)")):
        Detector.load(path)
    with pytest.raises(ValueError, match=re.escape("the anchors' stride is 16 px, the network's 32")):
        Detector(FCGN("mobilenet_v2"), AnchorConfig(stride=16), {})


def test_predict_maps_the_centre_crop_back_to_image_pixels():
    image = open_cornell(DEMO_ROOT).load_image("pcd0000")
    detector = zero_delta_detector()
    p = detector.predict(image)
    assert p.grasps.shape == (600, 5) and p.scores.shape == (600,) and p.deltas.shape == (600, 5)
    # The centre 320 crop of a 640 x 480 image starts at (160, 80): anchor (16, 16) -> (176, 96).
    expected = AnchorConfig().anchors((10, 10)).double().numpy() + [160, 80, 0, 0, 0]
    np.testing.assert_allclose(p.grasps, expected, atol=1e-4)
    np.testing.assert_allclose(p.anchors, expected, atol=1e-4)
    # worked out once for the image size: every prediction of it holds the same read-only array
    assert detector.predict(image).anchors is p.anchors and not p.anchors.flags.writeable
    # A 54 px anchor turned 15/45/75 deg reaches 33.1 / 38.2 px from its centre along x and
    # y, so only cells 1..8 of each axis (centres 48..272) keep all corners inside [-0.5,
    # 319.5]: 8 * 8 cells * 6 angles.
    assert p.inside.sum() == 384


def test_predict_computes_what_the_trained_model_computes_on_the_normalised_crop():
    # predict runs an inference copy: batch norms, the input normalisation and the heads folded
    # (network.fused). The shipped model's own outputs on its [0, 1] input are the reference.
    from grasp_viz.data import to_tensor

    detector = Detector.load()
    image = open_cornell(DEMO_ROOT).load_image("pcd0003")
    with torch.no_grad():
        out = detector.model(to_tensor(image[80:400, 160:480])[None])  # the centre 320 crop of 640 x 480
    p = detector.predict(image)
    np.testing.assert_allclose(p.deltas, out["deltas"][0].double(), atol=1e-4)
    np.testing.assert_allclose(p.scores, out["logits"][0].softmax(-1)[:, 1].double(), atol=1e-5)


def test_full_image_runs_fully_convolutionally():
    image = open_cornell(DEMO_ROOT).load_image("pcd0000")
    detector = zero_delta_detector()
    crop = detector.predict(image)  # the same image size, the other input: its own anchors
    p = detector.predict(image, full_image=True)
    assert p.grasps.shape == p.anchors.shape == (15 * 20 * 6, 5) and crop.anchors.shape == (600, 5)
    np.testing.assert_allclose(p.grasps, AnchorConfig().anchors((15, 20)).numpy(), atol=1e-4)
    np.testing.assert_allclose(p.anchors, p.grasps, atol=1e-4)


def test_top1_prefers_candidates_inside_the_input():
    grasps = np.arange(15, dtype=float).reshape(3, 5)
    p = Prediction(grasps, np.array([0.9, 0.5, 0.7]), grasps, grasps, np.array([False, True, True]), (1, 1))
    assert p.order().tolist() == [2, 1, 0]
    assert p.top1().tolist() == grasps[2].tolist()
    nothing_inside = Prediction(grasps, np.array([0.1, 0.5, 0.3]), grasps, grasps, np.zeros(3, bool), (1, 1))
    assert nothing_inside.top1().tolist() == grasps[1].tolist()


def test_checkpoint_round_trip_gives_the_same_predictions(tmp_path):
    detector = zero_delta_detector()
    torch.nn.init.normal_(detector.model.reg_head.weight, std=0.01)
    path = tmp_path / "model.pt"
    torch.save(checkpoint_dict(detector.model, detector.anchors, metrics={"val_top1": 0.5}), path)
    loaded = Detector.load(path)
    assert loaded.meta["metrics"] == {"val_top1": 0.5} and loaded.meta["model"]["backbone"] == "mobilenet_v2"
    image = open_cornell(DEMO_ROOT).load_image("pcd0003")
    a, b = detector.predict(image), loaded.predict(image)
    np.testing.assert_allclose(a.grasps, b.grasps, atol=1e-5)
    np.testing.assert_allclose(a.scores, b.scores, atol=1e-6)


def test_a_checkpoints_reranker_orders_the_ten_best_of_the_crop_and_nothing_else(tmp_path):
    detector = zero_delta_detector()
    torch.nn.init.normal_(detector.model.reg_head.bias, std=0.3)  # each of the k anchors its own width
    weights = np.zeros(len(FEATURES))
    weights[FEATURES.index("log_w")] = -1.0  # the narrowest of the 10 best first
    path = tmp_path / "model.pt"
    torch.save(checkpoint_dict(detector.model, detector.anchors, reranker=Reranker(
        np.zeros(len(FEATURES)), np.ones(len(FEATURES)), weights).to_json()), path)
    image = open_cornell(DEMO_ROOT).load_image("pcd0003")
    plain = Detector.load(path, rerank=False).predict(image)
    assert plain.ranked is None
    best = plain.score_order()[:10]
    assert plain.inside[best].all()  # (the 10 best of this model are inside: the re-ranker's candidates)
    narrowest = best[np.argsort(plain.grasps[best, 2], kind="stable")]
    ranked = Detector.load(path).predict(image)
    assert ranked.ranked.tolist() == narrowest.tolist() and ranked.order()[:10].tolist() == narrowest.tolist()
    assert ranked.top1().tolist() == plain.grasps[narrowest[0]].tolist() != plain.top1().tolist()
    assert sorted(ranked.order().tolist()) == list(range(len(plain.scores)))  # every anchor, once
    # fitted on plain scores of the centre crop: not applied to TTA votes or the full image
    assert Detector.load(path, tta=True).predict(image).ranked is None
    assert Detector.load(path).predict(image, full_image=True).ranked is None


def test_a_checkpoints_verifier_sorts_the_three_best_of_the_reranked_order_by_their_boxes(tmp_path):
    detector = zero_delta_detector()
    torch.nn.init.normal_(detector.model.reg_head.bias, std=0.3)  # each of the k anchors its own width
    weights = np.zeros(len(FEATURES))
    weights[FEATURES.index("log_w")] = -1.0  # the re-ranker: the narrowest of the 10 best first
    torch.manual_seed(0)
    verifier = VerifierNet().eval()
    path = tmp_path / "model.pt"
    torch.save(checkpoint_dict(detector.model, detector.anchors, reranker=Reranker(
        np.zeros(len(FEATURES)), np.ones(len(FEATURES)), weights).to_json(), verifier=verifier.state_dict()), path)
    loaded = Detector.load(path)
    assert "verifier" not in loaded.meta and loaded.verifier.state_dict().keys() == verifier.state_dict().keys()
    assert all(torch.equal(v, verifier.state_dict()[k]) for k, v in loaded.verifier.state_dict().items())
    assert "its verifier the 3 best by their pixels (--no-rerank: the paper's order)" in loaded.order_notice()
    assert Detector.load(path, rerank=False).verifier is None

    image = open_cornell(DEMO_ROOT).load_image("pcd0003")
    plain = Detector.load(path, rerank=False).predict(image)
    assert plain.ranked is None
    best = plain.score_order()[:10]
    narrowest = best[np.argsort(plain.grasps[best, 2], kind="stable")]  # the re-ranker's order
    with torch.no_grad():  # the stored verifier's own logits of the 3 it sorts
        logits = verifier(torch.from_numpy(patches(image, plain.grasps[narrowest[:3]]))).numpy()
    expected = narrowest[:3][np.argsort(-logits, kind="stable")].tolist() + narrowest[3:].tolist()
    assert loaded.predict(image).ranked.tolist() == expected

    class Smallest(torch.nn.Module):  # a stand-in verifier: the smaller the drawn box, the higher the logit
        def forward(self, x):
            return -x[:, 3].mean((1, 2))

    both = replace(loaded, verifier=Smallest())
    ranked = both.predict(image)
    head = narrowest[:3]
    area = plain.grasps[head, 2] * plain.grasps[head, 3]
    smallest_first = head[np.argsort(area, kind="stable")]
    assert ranked.ranked.tolist() == smallest_first.tolist() + narrowest[3:].tolist() != narrowest.tolist()
    assert ranked.top1().tolist() == plain.grasps[smallest_first[0]].tolist()
    # the verifier without the re-ranker sorts the 3 best by score; neither on TTA votes or the full image
    alone = replace(both, reranker=None).predict(image)
    assert alone.ranked.tolist() == best[:3][np.argsort(plain.grasps[best[:3], 2] * plain.grasps[best[:3], 3],
                                                        kind="stable")].tolist() + best[3:].tolist()
    assert Detector.load(path, tta=True).predict(image).ranked is None
    assert Detector.load(path).predict(image, full_image=True).ranked is None
    # a damaged verifier is refused on loading, naming the file
    broken = torch.load(path, weights_only=True)
    broken["verifier"]["head.bias"] = torch.tensor([float("inf")])
    torch.save(broken, tmp_path / "broken.pt")
    with pytest.raises(ValueError, match=re.escape(f"{tmp_path / 'broken.pt'} has a verifier with non-finite")):
        read_checkpoint(tmp_path / "broken.pt")


def test_load_like_keeps_the_tta_and_the_rerank_choice_for_the_next_checkpoint(tmp_path):
    detector = zero_delta_detector()
    reranker = Reranker(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), np.ones(len(FEATURES))).to_json()
    torch.save(checkpoint_dict(detector.model, detector.anchors, reranker=reranker), tmp_path / "a.pt")
    torch.save(checkpoint_dict(detector.model, detector.anchors, reranker=reranker), tmp_path / "b.pt")
    torch.save(checkpoint_dict(detector.model, detector.anchors), tmp_path / "none.pt")
    for tta, rerank in ((False, True), (False, False), (True, True)):
        first = Detector.load(tmp_path / "a.pt", tta=tta, rerank=rerank)
        after = first.load_like(tmp_path / "b.pt")  # e.g. the model a retrain adopts
        assert (after.meta["path"], after.tta, after.rerank) == (str(tmp_path / "b.pt"), tta, rerank)
        assert (after.reranker is not None) == rerank
    # a checkpoint without a re-ranker in between does not lose the choice for the one after it
    between = Detector.load(tmp_path / "a.pt").load_like(tmp_path / "none.pt")
    assert between.reranker is None and between.load_like(tmp_path / "b.pt").reranker is not None
    assert Detector.load(tmp_path / "none.pt", rerank=False).load_like(tmp_path / "b.pt").reranker is None


def test_bad_checkpoint_and_bad_image_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        Detector.load(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    torch.save({"weights": 1}, bad)
    with pytest.raises(ValueError, match="bad.pt is not a grasp-viz checkpoint"):
        Detector.load(bad)
    with pytest.raises(ValueError, match="uint8 RGB"):
        zero_delta_detector().predict(np.zeros((480, 640, 3), np.float32))


def test_read_checkpoint_wants_grasp_viz_keys_and_finite_weights(tmp_path):
    path = tmp_path / "model.pt"
    name = re.escape(str(path))
    model = FCGN("mobilenet_v2")
    torch.save(checkpoint_dict(model, AnchorConfig(), step=5, optimizer={"state": {}, "param_groups": []}), path)
    assert read_checkpoint(path, resumable=True)["step"] == 5
    torch.save(checkpoint_dict(model, AnchorConfig()), path)
    assert read_checkpoint(path)["model"] == {"backbone": "mobilenet_v2", "k": 6}
    with pytest.raises(ValueError, match=f"^{name} is not a grasp-viz checkpoint to resume: no optimizer, step "):
        read_checkpoint(path, resumable=True)
    torch.nn.init.constant_(model.cls_head.bias, float("inf"))
    torch.save(checkpoint_dict(model, AnchorConfig()), path)
    with pytest.raises(ValueError, match=fr"^{name} has non-finite \(NaN/inf\) weights: cls_head.bias$"):
        read_checkpoint(path)
    torch.save([1, 2], path)
    with pytest.raises(ValueError, match=f"^{name} is not a grasp-viz checkpoint: it holds a list, not a dict$"):
        read_checkpoint(path)
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        read_checkpoint(tmp_path / "missing.pt")


def test_weights_that_do_not_fit_their_model_name_the_file(tmp_path):
    path = tmp_path / "cut.pt"
    checkpoint = checkpoint_dict(FCGN("mobilenet_v2"), AnchorConfig())
    del checkpoint["state_dict"]["reg_head.bias"]
    torch.save(checkpoint, path)
    with pytest.raises(ValueError, match=f"^{re.escape(str(path))} is not a grasp-viz checkpoint: its weights do "
                                         "not fit a mobilenet_v2 FCGN with k=6$"):
        Detector.load(path)


def test_devices_resolve_and_a_missing_gpu_is_a_clear_error(monkeypatch):
    from grasp_viz.detector import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu") and resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="no CUDA GPU"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="must be auto, cpu or cuda"):
        resolve_device("tpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda") and resolve_device("cuda:1") == torch.device("cuda:1")


def test_predict_on_a_device_gives_the_cpus_answer():
    from grasp_viz.cornell import load_image
    from grasp_viz.paths import DEMO_ROOT

    image = load_image(DEMO_ROOT / "pcd0003r.png")
    device = "cuda" if torch.cuda.is_available() else "cpu"  # CI: the CPU path through the same code
    a, b = Detector.load(device="cpu").predict(image), Detector.load(device=device).predict(image)
    np.testing.assert_allclose(a.grasps, b.grasps, atol=1e-3)
    np.testing.assert_allclose(a.scores, b.scores, atol=1e-4)


def test_tta_views_are_the_symmetries_that_keep_the_pixel_grid():
    for size, count in (((4, 4), 8), ((3, 5), 4)):
        h, w = size
        views = tta_views(size)
        assert len(views) == count
        np.testing.assert_array_equal(views[0], [[1, 0, 0], [0, 1, 0]])
        pixels = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 2).astype(float)
        images = set()
        for view in views:
            moved = pixels @ view[:, :2].T + view[:, 2]
            # every pixel centre lands on a pixel centre, and no two on the same one
            assert sorted(map(tuple, moved.round(9))) == sorted(map(tuple, pixels))
            images.add(tuple(map(tuple, moved.round(9))))
        assert len(images) == count  # all different
    # the square's turn by 90 deg: the top-left corner goes to a neighbouring corner, not the opposite
    corner = tta_views((4, 4))[2][:, :2] @ [0, 0] + tta_views((4, 4))[2][:, 2]
    assert tuple(corner) in {(0.0, 3.0), (3.0, 0.0)}


def test_vote_rewards_the_grasp_every_view_finds():
    # View 0: a (score 0.6) and b (0.8), 100 px apart. View 1 finds a again (a twin turned 5
    # deg, 0.7) and something far away (0.9), nothing like b.
    a, b = [100, 100, 40, 20, 0], [200, 100, 40, 20, 0]
    grasps = np.array([[a, b], [[101, 100, 40, 20, 5], [300, 300, 40, 20, 0]]], float)
    scores = np.array([[0.6, 0.8], [0.7, 0.9]])
    inside = np.ones((2, 2), bool)
    np.testing.assert_allclose(vote(grasps, scores, inside), [(0.6 + 0.7) / 2, (0.8 + 0) / 2])
    # a twin turned 20 deg (>= 15) or a candidate outside the input does not vote
    turned = grasps.copy()
    turned[1, 0, 4] = 20
    np.testing.assert_allclose(vote(turned, scores, inside), [0.3, 0.4])
    np.testing.assert_allclose(vote(grasps, scores, np.array([[1, 1], [0, 1]], bool)), [0.3, 0.4])


class BrightCells(torch.nn.Module):
    """A stand-in network: every anchor's P(graspable) is its cell's mean brightness; no offsets.
    Like the inference copy that predict runs, it takes uint8 pixels."""

    stride = 32  # as FCGN's: 32 px cells

    def __init__(self, k=6):
        super().__init__()
        self.k = k

    def forward(self, pixels):
        cells = torch.nn.functional.avg_pool2d(pixels.float().mean(1, keepdim=True) / 255, 32)  # (B, 1, 10, 10)
        p = cells.flatten(1).repeat_interleave(self.k, 1).clamp(1e-4, 1 - 1e-4)  # (B, 600)
        logits = torch.stack([torch.zeros_like(p), torch.log(p / (1 - p))], -1)
        return {"deltas": torch.zeros(len(pixels), p.shape[1], 5), "logits": logits, "grid": (10, 10)}


def test_tta_maps_every_view_back_onto_the_plain_input():
    # A bright cell at column 2, row 6 of the crop: in each turned or mirrored view it sits in
    # another cell, and only when that view's candidates are mapped back does it vote for the
    # plain view's anchors of cell (2, 6). Its 6 anchors are closed under the views (+-15, 45, 75).
    image = np.full((480, 640, 3), 20, np.uint8)
    image[80 + 6 * 32:80 + 7 * 32, 160 + 2 * 32:160 + 3 * 32] = 255
    plain = Detector(BrightCells(), AnchorConfig(), {}).predict(image)
    tta = Detector(BrightCells(), AnchorConfig(), {}, tta=True).predict(image)
    np.testing.assert_array_equal(tta.grasps, plain.grasps)
    np.testing.assert_array_equal(tta.inside, plain.inside)
    cell = slice((6 * 10 + 2) * 6, (6 * 10 + 2) * 6 + 6)
    np.testing.assert_allclose(tta.scores[cell], plain.scores[cell], rtol=1e-5)  # every view agrees
    # a dim anchor can only lose: another view votes for it with its own twin's equal score, or not at all
    dim = plain.scores < 0.5
    assert np.all(tta.scores[dim] < plain.scores[dim] + 1e-9)
    assert tta.order()[0] // 6 == 6 * 10 + 2
