import numpy as np
import pytest
import torch

from grasp_viz.detector import Prediction
from grasp_viz.metric import is_correct
from grasp_viz.network import fused
from grasp_viz.data import Item
from grasp_viz.verify import (CROP_JITTERED, PATCH, PICK, SHIFT_PX, TURN_DEG, VerifierNet, at_cornell_scale,
                              crop_fitting_set, fit, fit_crops, from_state, jitter, patches, verified)


def ramps() -> np.ndarray:
    """A 256 x 256 image whose red is x and green is y: bilinear resampling is exact on it."""
    y, x = np.mgrid[0:256, 0:256]
    return np.stack([x, y, np.zeros_like(x)], axis=-1).astype(np.uint8)


def test_a_patch_is_the_boxs_surroundings_turned_to_its_angle_with_the_box_drawn():
    # the module docstring's worked example
    out = patches(ramps(), [[120, 120, 40, 8, 0], [120, 120, 40, 8, 90]])
    assert out.shape == (2, 4, PATCH, PATCH) and out.dtype == np.float32
    x, y = ((out[:, :2] + 0.5) * 255).round().astype(int).transpose(1, 0, 2, 3)  # (2, P, P) each: the ramps
    assert x[0, 10, 28] == 129 and y[0, 10, 28] == 120 + round((10 - 23.5) * 2)  # theta 0: columns along +x
    assert x[1, 10, 28] == 120 + round((10 - 23.5) * 2) and y[1, 10, 28] == 111  # theta 90: columns go up
    box = out[:, 3] > 0
    assert box.sum(axis=(1, 2)).tolist() == [80, 80]  # 20 x 4 patch pixels, as many at either angle
    assert box[0, 22:26, 14:34].all() and not box[0, 21].any() and not box[0, :, 13].any()
    assert set(np.unique(out[:, 3])) == {-0.5, 0.5}
    # channels-last memory, as the inference copy runs (Detector.verifier_net)
    assert torch.from_numpy(out).is_contiguous(memory_format=torch.channels_last) and not out.flags.c_contiguous


def test_the_inference_copy_folds_the_batch_norms_and_gives_the_same_logits():
    torch.manual_seed(0)
    net = VerifierNet()
    with torch.no_grad():  # batch norms that do something: statistics and affine of their own
        for module in net.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.5, 0.5), module.running_var.uniform_(0.5, 2.0)
                module.weight.uniform_(0.5, 1.5), module.bias.uniform_(-0.2, 0.2)
    net.eval()
    fast = fused(net.to(memory_format=torch.channels_last))
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
    assert all(p.is_contiguous(memory_format=torch.channels_last) for p in fast.parameters() if p.ndim == 4)
    x = torch.from_numpy(patches(ramps(), [[120, 120, 40, 8, 0], [100, 130, 30, 20, 45], [60, 60, 50, 10, -80]]))
    with torch.no_grad():
        np.testing.assert_allclose(fast(x).numpy(), net(x).numpy(), rtol=0, atol=1e-6)
        assert net(x).max() - net(x).min() > 1e-3  # logits a thousand times further apart


def test_jittered_boxes_stay_within_the_jitter_of_a_label_and_some_pass_the_rule():
    gts = np.array([[100, 100, 30, 20, 10], [200, 120, 40, 24, -60]], float)
    boxes = jitter(gts, 2000, np.random.default_rng(0))
    # each box is within SHIFT_PX along u and v and TURN_DEG of some label
    t = np.radians(gts[:, 4])
    d = boxes[:, None, :2] - gts[None, :, :2]  # (N, G, 2)
    along_u = d[..., 0] * np.cos(t) - d[..., 1] * np.sin(t)
    along_v = d[..., 0] * np.sin(t) + d[..., 1] * np.cos(t)
    turn = np.abs((boxes[:, None, 4] - gts[None, :, 4] + 90) % 180 - 90)
    near = (np.abs(along_u) <= SHIFT_PX) & (np.abs(along_v) <= SHIFT_PX) & (turn <= TURN_DEG)
    assert near.any(axis=1).all()
    assert ((-90 <= boxes[:, 4]) & (boxes[:, 4] < 90)).all() and (boxes[:, 2:4] > 0).all()
    passing = is_correct(boxes, gts).mean()
    assert 0.15 < passing < 0.35, passing  # both labels for the fit (docstring: a quarter here)
    assert np.array_equal(jitter(gts, 5, np.random.default_rng(3)), jitter(gts, 5, np.random.default_rng(3)))


def test_the_fit_learns_what_tells_boxes_apart_deterministically_leaving_the_callers_random_state():
    rng = np.random.default_rng(0)
    x = rng.normal(0, 0.1, (512, 4, PATCH, PATCH)).astype(np.float32)
    y = rng.random(512) < 0.5
    x[y, 3, 20:28, 12:36] += 0.5  # the passing ones have something in the middle of channel 3
    state = torch.random.get_rng_state()
    net = fit(x, y, seed=1)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert not net.training
    with torch.no_grad():
        logits = net(torch.from_numpy(x))
    assert ((logits > 0).numpy() == y).mean() > 0.95
    again = fit(x, y, seed=1).state_dict()
    assert all(torch.equal(v, again[k]) for k, v in net.state_dict().items())
    with pytest.raises(ValueError, match="one label each"):
        fit(x[:3], y[:2])


def test_the_verifier_reorders_the_best_three_and_leaves_the_rest():
    grasps = np.array([[120, 120, w, 10, 0] for w in (10, 30, 20, 40, 50)], float)
    prediction = Prediction(grasps, np.linspace(0.9, 0.5, 5), None, None, np.ones(5, bool), (1, 1))

    def widest(x):  # a stand-in net: the larger the drawn box, the higher the logit
        return x[:, 3].mean((1, 2))

    order = np.array([0, 1, 2, 3, 4])
    assert PICK == 3
    assert verified(prediction, ramps(), [widest], order).tolist() == [1, 2, 0, 3, 4]
    assert verified(prediction, ramps(), [widest], np.array([2, 4, 0, 1])).tolist() == [4, 2, 0, 1]
    assert verified(prediction, ramps(), [widest], np.array([3])).tolist() == [3]  # one: nothing to pick
    same = lambda x: torch.zeros(len(x))  # ties keep the order  # noqa: E731
    assert verified(prediction, ramps(), [same], order).tolist() == order.tolist()
    # the lever's variants (cv-rerank --pick, --verifier-crops, --rerank-weight): among the 5 best ...
    assert verified(prediction, ramps(), [widest], order, pick=5).tolist() == [4, 3, 1, 2, 0]
    # ... the mean of two nets' logits: widest and its opposite cancel, so the order stays ...
    narrowest = lambda x: -widest(x)  # noqa: E731
    assert verified(prediction, ramps(), [widest, narrowest], order, pick=5).tolist() == order.tolist()
    # ... and the prior (the re-ranker's logits of the order's first), times its weight, decides
    prior = np.array([0.0, 0.0, 1.0, 0.0, 0.0])
    assert verified(prediction, ramps(), [widest, narrowest], order, 5, prior, 2.0).tolist() == [2, 0, 1, 3, 4]
    assert verified(prediction, ramps(), [widest, narrowest], order, 5, prior, 0.0).tolist() == order.tolist()
    # the prior weighs as much as the nets' logits do: a prior of 1 on candidate 0 at a weight just
    # over the gap between widest's logits for candidates 1 and 0 puts 0 first, just under it not
    spread = widest(torch.from_numpy(patches(ramps(), grasps[[0, 1]]))).numpy()
    gap = float(spread[1] - spread[0])
    assert verified(prediction, ramps(), [widest], order, 3, np.array([1.0, 0, 0]), 1.01 * gap).tolist()[0] == 0
    assert verified(prediction, ramps(), [widest], order, 3, np.array([1.0, 0, 0]), 0.99 * gap).tolist()[0] == 1


def test_a_fit_from_a_start_begins_at_its_weights_and_leaves_them_as_they_were():
    rng = np.random.default_rng(1)
    x = rng.normal(0, 0.1, (256, 4, PATCH, PATCH)).astype(np.float32)
    y = rng.random(256) < 0.5
    x[y, 3, 20:28, 12:36] += 0.5
    start = fit(x, y, seed=5).state_dict()
    kept = {k: v.clone() for k, v in start.items()}
    scratch, started = fit(x, y, seed=2).state_dict(), fit(x, y, seed=2, start=start).state_dict()
    assert all(torch.equal(v, kept[k]) for k, v in start.items())  # the start is read, not trained in place
    again = fit(x, y, seed=2, start=start).state_dict()
    assert all(torch.equal(v, again[k]) for k, v in started.items())  # deterministic
    # a second fit from the start ends nearer to it than a fit from random weights does
    key = "blocks.0.0.weight"
    assert (started[key] - start[key]).norm() < 0.5 * (scratch[key] - start[key]).norm()


def test_a_crop_is_brought_to_cornells_pixels_as_training_brings_it():
    # a 224 crop at scale 1 / 0.7 is the whole 320 network input: crop pixel centre 70 -> 100.21
    # ((70 + 0.5) / 0.7 - 0.5: pixel centres at +0.5), sizes by 1 / 0.7, angles as they were
    image = np.zeros((224, 224, 3), np.uint8)
    image[30:41, 60:81] = 255  # rows 30-40, columns 60-80: centre (70, 35)
    item = Item("c", image, np.array([[70.0, 35.0, 14.0, 7.0, 30.0]]), 1 / 0.7)
    big, gts = at_cornell_scale(item)
    assert big.shape == (320, 320, 3)
    np.testing.assert_allclose(gts, [[70.5 / 0.7 - 0.5, 35.5 / 0.7 - 0.5, 20.0, 10.0, 30.0]], atol=1e-9)
    rows, cols = np.nonzero(big[..., 0] > 127)
    assert (cols.min() + cols.max()) / 2 == pytest.approx(gts[0, 0], abs=0.75)
    assert (rows.min() + rows.max()) / 2 == pytest.approx(gts[0, 1], abs=0.75)
    assert cols.max() - cols.min() + 1 == pytest.approx(21 / 0.7, abs=1.5)  # 30 px wide, not 21


def test_the_crops_start_is_fitted_on_boxes_jittered_around_each_crops_labels():
    rng = np.random.default_rng(2)
    crops = [Item(f"c{i}", rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
                  np.array([[112.0, 112.0, 40.0, 20.0, 10.0 * i]]), 1 / 0.7) for i in range(3)]
    bare = Item("none", crops[0].image, np.zeros((0, 5)), 1 / 0.7)
    x, y = crop_fitting_set(crops + [bare], seed=4)
    assert x.shape == (3 * CROP_JITTERED, 4, PATCH, PATCH) and y.shape == (3 * CROP_JITTERED,)
    assert 0.15 < y.mean() < 0.6  # jittered around a lone label: some pass the rule, most not
    # the boxes are drawn at Cornell's pixel size: a 40 x 20 label is 57 x 29 px there, 28.6 x 14.3
    # patch pixels (2 image px each), about 408 of them (408 * exp(N(0, 0.3))^2 at the median), not
    # the 200 of the crop's own 40 x 20 px
    drawn = (x[:, 3] > 0).sum((1, 2))
    assert 300 < np.median(drawn) < 550, np.median(drawn)
    net, again = fit_crops(crops + [bare], seed=4), fit(x, y, seed=4)
    assert isinstance(net, VerifierNet) and not net.training
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in net.state_dict().items())  # fit on that set
    assert fit_crops([bare]) is None and crop_fitting_set([bare]) is None


def test_a_stored_verifier_loads_and_a_bad_one_is_refused_naming_the_file():
    net = VerifierNet()
    back = from_state(net.state_dict(), "m.pt")
    x = torch.randn(2, 4, PATCH, PATCH)
    with torch.no_grad():
        assert torch.equal(back(x), net.eval()(x))
    state = net.state_dict()
    with pytest.raises(ValueError, match="m.pt has a verifier that is not a dict of tensors"):
        from_state([1, 2], "m.pt")
    with pytest.raises(ValueError, match="m.pt has a verifier of another shape"):
        from_state({k: v for k, v in state.items() if k != "head.bias"}, "m.pt")
    with pytest.raises(ValueError, match="m.pt has a verifier with non-finite"):
        from_state({**state, "head.bias": torch.tensor([float("nan")])}, "m.pt")
