import numpy as np
import pytest
import torch

from grasp_viz.network import BACKBONES, FCGN, MobileNetV2, ResNet, flatten_anchors, load_imagenet

# Published parameter counts of torchvision's full ImageNet models (classifier included).
TORCHVISION_PARAMS = {
    "mobilenet_v2": 3_504_872,
    "resnet18": 11_689_512,
    "resnet34": 21_797_672,
    "resnet50": 25_557_032,
    "resnet101": 44_549_160,
}


@pytest.mark.parametrize("backbone", list(BACKBONES))
def test_output_shapes_at_320(backbone):
    batch = 1 if backbone == "resnet101" else 2  # keep the biggest one fast on CPU
    model = FCGN(backbone, k=6).eval()
    with torch.no_grad():
        out = model(torch.rand(batch, 3, 320, 320))
    assert out["deltas"].shape == (batch, 600, 5)
    assert out["logits"].shape == (batch, 600, 2)
    assert out["grid"] == (10, 10)
    assert all(type(n) is int for n in out["grid"])


@pytest.mark.parametrize("backbone", ["mobilenet_v2", "resnet18"])
def test_fully_convolutional_640x480(backbone):
    model = FCGN(backbone, k=6).eval()
    with torch.no_grad():
        out = model(torch.rand(1, 3, 480, 640))
    assert out["grid"] == (15, 20)  # (H, W)
    assert out["deltas"].shape == (1, 1800, 5)
    assert out["logits"].shape == (1, 1800, 2)


def test_flatten_anchors_order_is_cell_major():
    b, k, c, h, w = 2, 3, 5, 4, 6
    # Encode (batch, anchor, coordinate, row, col) into each value so every row can be checked.
    bi, ai, ji, ri, ci = torch.meshgrid(*(torch.arange(n) for n in (b, k, c, h, w)), indexing="ij")
    code = bi * 10_000 + ai * 1000 + ji * 100 + ri * 10 + ci
    x = code.reshape(b, k * c, h, w)  # channel a*C + j is coordinate j of anchor a
    out = flatten_anchors(x, k)
    assert out.shape == (b, h * w * k, c)
    for row, col, a in [(0, 0, 0), (0, 1, 0), (1, 0, 2), (3, 5, 1), (2, 4, 2)]:
        expected = 1 * 10_000 + a * 1000 + torch.arange(c) * 100 + row * 10 + col
        assert torch.equal(out[1, (row * w + col) * k + a], expected)


def test_head_channels_map_to_anchor_and_cell():
    torch.manual_seed(0)
    k = 6
    model = FCGN("mobilenet_v2", k=k).eval()
    with torch.no_grad():
        # Zero weights leave only the bias: channel a*5 + j carries 10a + j, a*2 + c carries 10a + c.
        for head, n in ((model.reg_head, 5), (model.cls_head, 2)):
            head.weight.zero_()
            head.bias.copy_(torch.tensor([10.0 * a + j for a in range(k) for j in range(n)]))
        out = model(torch.rand(1, 3, 64, 96))  # grid (2, 3)
    h, w = out["grid"]
    assert (h, w) == (2, 3)
    for row in range(h):
        for col in range(w):
            for a in range(k):
                i = (row * w + col) * k + a
                assert out["deltas"][0, i].tolist() == [10.0 * a + j for j in range(5)]
                assert out["logits"][0, i].tolist() == [10.0 * a, 10.0 * a + 1]


def model_with_random_heads() -> FCGN:
    """A MobileNetV2 FCGN in eval mode whose heads hold random filters and biases (the init's
    zero biases would hide a bias in the wrong place)."""
    torch.manual_seed(0)
    model = FCGN("mobilenet_v2", k=6).eval()
    with torch.no_grad():
        for head in (model.reg_head, model.cls_head):
            head.weight.normal_(std=0.01)
            head.bias.normal_()
    return model


def test_the_heads_run_as_one_convolution_and_give_what_each_gives_alone():
    model = model_with_random_heads()
    with torch.no_grad():
        seen = []
        model.backbone.register_forward_hook(lambda module, args, out: seen.append(out))
        out = model(torch.rand(2, 3, 64, 96))
        features = seen[0]
        np.testing.assert_allclose(out["deltas"], flatten_anchors(model.reg_head(features), 6), atol=1e-5)
        np.testing.assert_allclose(out["logits"], flatten_anchors(model.cls_head(features), 6), atol=1e-5)


def test_the_inference_copy_runs_the_heads_as_one_matrix_product_of_the_same_convolution():
    from grasp_viz.network import conv3x3_by_matrix, conv3x3_matrix, fused

    model = model_with_random_heads()
    fast = fused(model)
    assert model.heads_matrix is None and fast.heads_matrix.shape == (42 * 9, 1280)
    features = torch.rand(2, 1280, 3, 4)  # two images, a grid that is not square
    with torch.no_grad():
        for got, want in zip(fast.heads(features), model.heads(features)):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
    # By hand: one filter whose only tap is the top-left one, weight 2, bias 1, reads the
    # input one cell up and one left: output (y, x) = 2 f(y - 1, x - 1) + 1, and 1 on the
    # first row and column, where that cell is padding.
    weight = torch.zeros(1, 1, 3, 3)
    weight[0, 0, 0, 0] = 2.0
    f = torch.arange(12.0).view(1, 1, 3, 4)
    out = conv3x3_by_matrix(f, conv3x3_matrix(weight), torch.ones(1))
    assert out[0, 0].tolist() == [[1, 1, 1, 1], [1, 1, 3, 5], [1, 9, 11, 13]]


def test_head_init():
    torch.manual_seed(0)
    model = FCGN("resnet18", k=6)
    assert model.reg_head.weight.std().item() == pytest.approx(0.001, rel=0.05)
    assert model.cls_head.weight.std().item() == pytest.approx(0.01, rel=0.05)
    assert not model.reg_head.bias.any() and not model.cls_head.bias.any()


def test_normalisation_is_inside_forward():
    model = FCGN("mobilenet_v2").eval()
    # An image equal to the ImageNet mean reaches the backbone as exact zeros.
    seen = []
    model.backbone.register_forward_pre_hook(lambda module, args: seen.append(args[0]))
    with torch.no_grad():
        model(torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1).expand(1, 3, 32, 32))
    assert seen[0].abs().max().item() < 1e-6
    assert "mean" not in model.state_dict()  # buffers are not checkpointed


def test_attributes_and_unknown_backbone():
    model = FCGN("resnet34", k=4)
    assert (model.backbone_name, model.k, model.stride) == ("resnet34", 4, 32)
    with pytest.raises(ValueError, match="resnet50"):
        FCGN("vgg16")
    with pytest.raises(ValueError, match="output stride 8: one of 32, 16 px"):
        FCGN(output_stride=8)


@pytest.mark.parametrize("backbone", ["mobilenet_v2", "resnet18", "resnet50"])
def test_output_stride_16_is_the_same_backbone_sampled_twice_as_densely(backbone, request):
    # The atrous algorithm is exact: with the stride-32 model's weights, the dilated backbone's
    # features at every other cell are the stride-32 features (eval mode: batch norms per pixel),
    # borders included (zero padding 2 at dilation 2 covers what padding 1 covered).
    torch.manual_seed(0)
    coarse = FCGN(backbone).eval()
    if backbone == "mobilenet_v2":  # at its random init MobileNetV2's features vanish (1e-8)
        load_imagenet(coarse, request.getfixturevalue("mobilenet_weights"))
    fine = FCGN(backbone, output_stride=16).eval()
    fine.load_state_dict(coarse.state_dict())  # the same weights: nothing to learn anew but the heads' map
    x = torch.rand(1, 3, 96, 128)
    with torch.no_grad():
        a, b = coarse.backbone(x), fine.backbone(x)
        out = fine(torch.rand(2, 3, 320, 320))
    assert a.shape[-2:] == (3, 4) and b.shape[-2:] == (6, 8) and fine.stride == 16
    assert a.std() > 0.1  # features of a working scale, not a vanished signal
    torch.testing.assert_close(b[..., ::2, ::2], a, rtol=1e-3, atol=1e-4)  # float sums in another order
    assert not torch.allclose(b[..., 1::2, 1::2], a, atol=1e-2)  # the cells between are new
    assert out["grid"] == (20, 20) and out["deltas"].shape == (2, 2400, 5) and out["logits"].shape == (2, 2400, 2)


def test_rejects_non_rgb_input():
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        FCGN("mobilenet_v2")(torch.rand(1, 1, 64, 64))


@pytest.mark.parametrize("backbone, channels", [
    ("mobilenet_v2", 1280), ("resnet18", 512), ("resnet34", 512), ("resnet50", 2048), ("resnet101", 2048),
])
def test_parameter_count_matches_torchvision(backbone, channels):
    features = BACKBONES[backbone]()
    assert features.out_channels == channels
    # The ImageNet head we leave out is Linear(channels, 1000) in both families.
    classifier = channels * 1000 + 1000
    assert sum(p.numel() for p in features.parameters()) + classifier == TORCHVISION_PARAMS[backbone]


def test_resnet_bottleneck_is_v1_5():
    # Parameter counts and output shapes cannot tell v1 (stride on the first 1x1) from v1.5.
    first = ResNet(50).layer2[0]
    assert (first.conv1.stride, first.conv2.stride, first.downsample[0].stride) == ((1, 1), (2, 2), (2, 2))


def test_mobilenet_keys_match_the_imagenet_file(mobilenet_weights):
    state = torch.load(mobilenet_weights, map_location="cpu", weights_only=True)
    file_shapes = {key: value.shape for key, value in state.items() if not key.startswith("classifier.")}
    ours = {key: value.shape for key, value in MobileNetV2().state_dict().items()}
    assert len(ours) == len(file_shapes) == 312
    assert ours == file_shapes


def test_load_imagenet_into_fcgn(mobilenet_weights):
    state = torch.load(mobilenet_weights, map_location="cpu", weights_only=True)
    model = FCGN("mobilenet_v2")
    assert not torch.equal(model.backbone.features[0][0].weight, state["features.0.0.weight"])
    load_imagenet(model, mobilenet_weights)
    loaded = model.backbone.state_dict()
    assert torch.equal(loaded["features.0.0.weight"], state["features.0.0.weight"])
    assert all(torch.equal(loaded[key], state[key]) for key in loaded)
    assert not any(key.startswith("classifier") for key in model.state_dict())


def test_load_imagenet_wrong_architecture(mobilenet_weights):
    with pytest.raises(ValueError, match=r"mobilenet_v2-b0353104\.pth is not an ImageNet resnet50.*missing.*conv1"):
        load_imagenet(FCGN("resnet50"), mobilenet_weights)


def test_load_imagenet_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="resnet18.*nope.pth"):
        load_imagenet(ResNet(18), tmp_path / "nope.pth")


def test_load_imagenet_resnet50_with_fc(tmp_path):
    torch.manual_seed(0)
    source = ResNet(50)
    state = {**source.state_dict(), "fc.weight": torch.randn(1000, 2048), "fc.bias": torch.randn(1000)}
    path = tmp_path / "resnet50.pth"
    torch.save(state, path)
    model = FCGN("resnet50")
    load_imagenet(model, path)
    assert torch.equal(model.backbone.layer4[2].conv3.weight, source.layer4[2].conv3.weight)


def test_load_imagenet_reports_wrong_shapes(tmp_path):
    # Same keys, one tensor of another shape (as a different-width variant would have).
    state = ResNet(18).state_dict()
    state["conv1.weight"] = torch.zeros(32, 3, 7, 7)
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"1 wrong-shape \(e\.g\. conv1\.weight\)"):
        load_imagenet(ResNet(18), path)


@pytest.mark.parametrize("backbone", ["mobilenet_v2", "resnet18", "resnet50"])
def test_the_fused_inference_copy_gives_the_same_outputs_without_batch_norms(backbone):
    from grasp_viz.network import fused

    torch.manual_seed(0)
    model = FCGN(backbone).train()
    for m in model.modules():  # statistics and affine parameters a trained model would have
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5), m.bias.data.uniform_(-0.2, 0.2)
    model.eval()
    pixels = torch.randint(0, 256, (2, 3, 96, 128), dtype=torch.uint8)
    for layout in (torch.contiguous_format, torch.channels_last):  # channels-last: as Detector runs it
        fast = fused(model.to(memory_format=layout))
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
        assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())  # the original untouched
        with torch.no_grad():
            a, b = model(pixels.float() / 255), fast(pixels)  # the copy takes the pixels: it normalises
            # The features too: the heads' small initial weights would hide their differences.
            features = model.backbone((pixels.float() / 255 - model.mean) / model.std)
            torch.testing.assert_close(fast.backbone(pixels), features, rtol=1e-3, atol=1e-3)
        assert a["grid"] == b["grid"] == (3, 4)
        for key in ("deltas", "logits"):
            torch.testing.assert_close(b[key], a[key], rtol=1e-3, atol=1e-3)  # float32 sums in another order: 2e-4 seen through resnet50
    with pytest.raises(TypeError, match="uint8"):  # floats in [0, 1] would run 255 times too dark
        fast(pixels.float() / 255)


def test_the_first_convolution_normalises_raw_pixels_and_pads_with_the_mean():
    from grasp_viz.network import PixelConv

    # By hand: mean 0.2 and std 1/255 normalise pixel p to p - 51, and the padding to 0. One
    # filter whose only tap is the top-left one on channel 0, weight 2, bias 1: output (y, x) =
    # 2 (p(y - 1, x - 1) - 51) + 1, and 1 on the first row and column, where that is padding.
    conv = torch.nn.Conv2d(3, 1, 3, padding=1)
    with torch.no_grad():
        conv.weight.zero_(), conv.weight[0, 0, 0, 0].fill_(2.0), conv.bias.fill_(1.0)
    pixels = torch.zeros(1, 3, 2, 2, dtype=torch.uint8)
    pixels[0, 0] = torch.tensor([[100, 52], [51, 255]])
    folded = PixelConv(conv, torch.full((3,), 0.2), torch.full((3,), 1 / 255))
    torch.testing.assert_close(folded(pixels)[0, 0], torch.tensor([[1.0, 1.0], [1.0, 99.0]]), rtol=0, atol=1e-4)
