import numpy as np
import pytest
import torch

from grasp_viz.detector import Prediction
from grasp_viz.metric import is_correct
from grasp_viz.network import fused
from grasp_viz.verify import (PATCH, PICK, SHIFT_PX, TURN_DEG, VerifierNet, fit, from_state, jitter, patches,
                              verified)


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
    assert verified(prediction, ramps(), widest, order).tolist() == [1, 2, 0, 3, 4]
    assert verified(prediction, ramps(), widest, np.array([2, 4, 0, 1])).tolist() == [4, 2, 0, 1]
    assert verified(prediction, ramps(), widest, np.array([3])).tolist() == [3]  # one: nothing to pick
    same = lambda x: torch.zeros(len(x))  # ties keep the order  # noqa: E731
    assert verified(prediction, ramps(), same, order).tolist() == order.tolist()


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
