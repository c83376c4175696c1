"""The FCGN network (Zhou et al., IROS 2018): a stride-32 backbone and two 3x3 conv heads.

Backbones are written with torchvision's exact module names, so torchvision ImageNet state
dicts load with ``strict=True`` (torchvision itself is not a dependency):

* ``MobileNetV2`` (width 1.0), the default: ``features.0`` ... ``features.18``, 1280 channels.
* ``ResNet`` 18/34 (BasicBlock, 512 channels) and 50/101 (Bottleneck, v1.5: stride on the
  3x3 conv, 2048 channels): ``conv1, bn1, layer1`` ... ``layer4``.

Both stop before the ImageNet classifier (``classifier`` / ``fc``), which FCGN does not use;
``load_imagenet`` drops those keys from the file and loads everything else strictly.

At stride 32 a 320x320 input gives a 10x10 grid and 640x480 a 15x20 grid (H x W).
``output_stride=16`` (not the paper's) keeps the last stage at the resolution before it, its
3x3 convolutions dilated by 2 instead (DeepLab's atrous backbone, Chen et al. 2017): the same
weights, a 20x20 grid at 320 px, anchors 16 px apart. Why: on folder 01 a top-1's centre stays
near its anchor's centre along the jaw axis, so a finer grid might place it nearer the GT. As a
fine-tune from stride-32 weights it scored no better (model/README.md, "Output stride 16").
Outputs are per anchor, ordered cell-major: anchor ``a`` of the cell at ``(row, col)`` is
index ``(row * W + col) * k + a``.
"""

from __future__ import annotations

import copy
import warnings
from functools import partial
from pathlib import Path

import torch
from torch import Tensor, nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# The ImageNet classification heads in torchvision state dicts (MobileNetV2, ResNet).
IMAGENET_HEAD_PREFIXES = ("classifier.", "fc.")


def _kaiming_init(module: nn.Module) -> None:
    """torchvision's init for training from scratch: He-normal convs (fan-out), BN 1 / 0."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


# --- MobileNetV2 -------------------------------------------------------------------------


def _conv_bn_relu6(c_in: int, c_out: int, kernel: int, stride: int = 1, groups: int = 1,
                   dilation: int = 1) -> nn.Sequential:
    """torchvision's ``Conv2dNormActivation``: children ``0`` conv, ``1`` BN, ``2`` ReLU6."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride, padding=dilation * (kernel // 2), dilation=dilation, groups=groups,
                  bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU6(inplace=True),
    )


class InvertedResidual(nn.Module):
    """Expand (1x1) -> depthwise 3x3 -> linear project (1x1), plus identity when shapes allow."""

    def __init__(self, c_in: int, c_out: int, stride: int, expand_ratio: int, dilation: int = 1):
        super().__init__()
        hidden = c_in * expand_ratio
        self.use_residual = stride == 1 and c_in == c_out
        # With expand_ratio 1 torchvision omits the expansion, which shifts the child indices.
        expand = [_conv_bn_relu6(c_in, hidden, 1)] if expand_ratio != 1 else []
        self.conv = nn.Sequential(
            *expand,
            _conv_bn_relu6(hidden, hidden, 3, stride, groups=hidden, dilation=dilation),
            nn.Conv2d(hidden, c_out, 1, bias=False),
            nn.BatchNorm2d(c_out),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv(x) if self.use_residual else self.conv(x)


class MobileNetV2(nn.Module):
    """MobileNetV2 (width 1.0) up to ``features.18``: (B, 3, H, W) -> (B, 1280, H/s, W/s),
    s = ``output_stride`` (32, or 16: the 160-channel stage does not stride, and from its second
    block on its depthwise convolutions and the next stage's are dilated by 2)."""

    arch = "mobilenet_v2"
    out_channels = 1280
    # (expand ratio t, output channels c, repeats n, first stride s), from the paper's Table 2.
    SETTINGS = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1))

    def __init__(self, output_stride: int = 32):
        super().__init__()
        layers = [_conv_bn_relu6(3, 32, 3, stride=2)]
        c_in, stride, dilation = 32, 2, 1
        for t, c, n, s in self.SETTINGS:
            if stride * s > output_stride:  # dilate instead of striding: the same receptive field
                s, next_dilation = 1, dilation * s
            else:
                stride, next_dilation = stride * s, dilation
            for i in range(n):
                layers.append(InvertedResidual(c_in, c, s if i == 0 else 1, t, dilation if i == 0 else next_dilation))
                c_in = c
            dilation = next_dilation
        layers.append(_conv_bn_relu6(c_in, self.out_channels, 1))
        self.features = nn.Sequential(*layers)
        _kaiming_init(self)

    def forward(self, x: Tensor) -> Tensor:
        return self.features(x)


# --- ResNet ------------------------------------------------------------------------------


class BasicBlock(nn.Module):
    """Two 3x3 convs (ResNet-18/34); ``downsample`` matches the shortcut when shapes change."""

    expansion = 1

    def __init__(self, c_in: int, planes: int, stride: int, downsample: nn.Module | None,
                 dilation: tuple[int, int] = (1, 1)):
        super().__init__()
        d1, d2 = dilation  # of the (strided) first 3x3 conv, of the second
        self.conv1 = nn.Conv2d(c_in, planes, 3, stride, padding=d1, dilation=d1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=d2, dilation=d2, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + shortcut)


class Bottleneck(nn.Module):
    """1x1 reduce -> 3x3 -> 1x1 expand (x4) (ResNet-50/101); v1.5: the 3x3 conv has the stride."""

    expansion = 4

    def __init__(self, c_in: int, planes: int, stride: int, downsample: nn.Module | None,
                 dilation: tuple[int, int] = (1, 1)):
        super().__init__()
        d = dilation[0]  # of the (strided) 3x3 conv; no 3x3 conv follows it
        self.conv1 = nn.Conv2d(c_in, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, padding=d, dilation=d, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + shortcut)


# depth -> (block, blocks per stage), from the ResNet paper's Table 1.
RESNET_LAYERS = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
    101: (Bottleneck, (3, 4, 23, 3)),
}


def _resnet_stage(block: type[BasicBlock | Bottleneck], c_in: int, planes: int, n: int, stride: int,
                  dilate: bool = False) -> nn.Sequential:
    """``n`` blocks; the first one strides and, if the shape changes, projects the shortcut.
    ``dilate``: none strides, and every 3x3 convolution after the one that would have strided
    is dilated by ``stride`` instead, so that the features at every ``stride``-th pixel are
    exactly the striding stage's (torchvision's ``replace_stride_with_dilation`` leaves a
    BasicBlock's second convolution undilated, which is not).
    """
    c_out = planes * block.expansion
    dilation, stride = (stride, 1) if dilate else (1, stride)
    downsample = None
    if stride != 1 or c_in != c_out:
        downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))
    return nn.Sequential(block(c_in, planes, stride, downsample, (1, dilation)),
                         *(block(c_out, planes, 1, None, (dilation, dilation)) for _ in range(n - 1)))


class ResNet(nn.Module):
    """ResNet up to ``layer4``: (B, 3, H, W) -> (B, 512 or 2048, H/s, W/s), s = ``output_stride``
    (32, or 16: ``layer4`` does not stride, and its 3x3 convolutions after the first are dilated by 2)."""

    def __init__(self, depth: int, output_stride: int = 32):
        super().__init__()
        block, blocks_per_stage = RESNET_LAYERS[depth]
        self.arch = f"resnet{depth}"
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        stages, c_in = [], 64
        for planes, n, stride in zip((64, 128, 256, 512), blocks_per_stage, (1, 2, 2, 2)):
            stages.append(_resnet_stage(block, c_in, planes, n, stride, dilate=planes == 512 and output_stride == 16))
            c_in = planes * block.expansion
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.out_channels = c_in
        _kaiming_init(self)

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))  # (B, 64, H/4, W/4)
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


OUTPUT_STRIDES = (32, 16)  # the paper's, and the dilated last stage (module docstring)
BACKBONES = {
    "mobilenet_v2": MobileNetV2,
    "resnet18": partial(ResNet, 18),
    "resnet34": partial(ResNet, 34),
    "resnet50": partial(ResNet, 50),
    "resnet101": partial(ResNet, 101),
}


# --- FCGN --------------------------------------------------------------------------------


def flatten_anchors(x: Tensor, k: int) -> Tensor:
    """Head output to one row per anchor, cell-major.

    Args:
        x: ``(B, k*C, H, W)``; channel ``a*C + j`` is value ``j`` of anchor ``a``.
        k: anchors per cell.
    Returns:
        ``(B, H*W*k, C)``; row ``(row * W + col) * k + a`` is anchor ``a`` of cell ``(row, col)``.
    """
    b, kc, h, w = x.shape
    # (B, k*C, H, W) -> (B, H, W, k*C) -> (B, H*W*k, C)
    return x.permute(0, 2, 3, 1).reshape(b, h * w * k, kc // k)


class FCGN(nn.Module):
    """Fully convolutional grasp detector: backbone + sibling 3x3 regression / class heads.

    ``forward(images)`` takes ``(B, 3, H, W)`` RGB in [0, 1] (ImageNet normalisation is
    applied inside; the inference copy, ``fused``, takes uint8 pixels) and returns raw outputs
    only, no loss, decoding or softmax:

    * ``"deltas"``: ``(B, H'*W'*k, 5)``, the encoded ``(x, y, w, h, theta)`` offsets per anchor;
    * ``"logits"``: ``(B, H'*W'*k, 2)``; class 1 = graspable, class 0 = not graspable;
    * ``"grid"``: ``(H', W')``, python ints, the feature map size (``H / stride``, ``W / stride``).

    Rows are ordered ``(row * W' + col) * k + a`` (see ``flatten_anchors``).
    """

    def __init__(self, backbone: str = "mobilenet_v2", k: int = 6, output_stride: int = 32):
        super().__init__()
        if backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {backbone!r}; choices: {', '.join(BACKBONES)}")
        if output_stride not in OUTPUT_STRIDES:
            raise ValueError(f"output stride {output_stride!r}: one of {', '.join(map(str, OUTPUT_STRIDES))} px")
        self.backbone_name = backbone
        self.k = k
        self.stride = output_stride  # input pixels per feature-map cell
        self.backbone = BACKBONES[backbone](output_stride=output_stride)
        c = self.backbone.out_channels
        self.reg_head = nn.Conv2d(c, 5 * k, 3, padding=1)
        self.cls_head = nn.Conv2d(c, 2 * k, 3, padding=1)
        # The co-author's init: near-zero deltas (anchors as they are) and near-uniform scores.
        nn.init.normal_(self.reg_head.weight, std=0.001)
        nn.init.normal_(self.cls_head.weight, std=0.01)
        nn.init.zeros_(self.reg_head.bias)
        nn.init.zeros_(self.cls_head.bias)
        # Buffers follow .to(device); not persistent, so checkpoints hold only learned state.
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        # Set by ``fused`` only: both heads' filters as one matrix (``conv3x3_matrix``).
        self.register_buffer("heads_matrix", None, persistent=False)
        self.register_buffer("heads_bias", None, persistent=False)

    def forward(self, images: Tensor) -> dict[str, Tensor | tuple[int, int]]:
        # A 1-channel batch would broadcast against the 3-channel mean and run silently.
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images of shape (B, 3, H, W), got {tuple(images.shape)}")
        # (x - mean) / std as one multiply-add: one pass over the input instead of two. The
        # inference copy has no mean: its first convolution normalises (``PixelConv``).
        x = images if self.mean is None else torch.addcmul(-self.mean / self.std, images, 1 / self.std)
        features = self.backbone(x)  # (B, C, H', W')
        h, w = features.shape[-2:]
        deltas, logits = self.heads(features)
        return {
            "deltas": flatten_anchors(deltas, self.k),  # (B, H'*W'*k, 5)
            "logits": flatten_anchors(logits, self.k),  # (B, H'*W'*k, 2)
            "grid": (h, w),
        }

    def heads(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """``(B, C, H', W')`` features -> the regression ``(B, 5k, H', W')`` and classification
        ``(B, 2k, H', W')`` maps. The sibling heads run as one convolution over their stacked
        filters: the same function in one call, cheaper on a CPU than two (bench figure 1d).
        The inference copy (``fused``) runs that convolution as a matrix product and a fold."""
        if self.heads_matrix is not None:
            out = conv3x3_by_matrix(features, self.heads_matrix, self.heads_bias)
        else:
            out = nn.functional.conv2d(features, torch.cat([self.reg_head.weight, self.cls_head.weight]),
                                       torch.cat([self.reg_head.bias, self.cls_head.bias]), padding=1)
        return out.split([5 * self.k, 2 * self.k], dim=1)


def conv3x3_matrix(weight: Tensor) -> Tensor:
    """The filters ``(O, C, 3, 3)`` of a 3x3 convolution (stride 1, zero padding 1) as the
    ``(O*9, C)`` matrix that ``conv3x3_by_matrix`` multiplies the features by.

    Row ``o*9 + 3i + j`` holds tap ``(2 - i, 2 - j)`` of filter ``o``: ``fold`` adds column block
    ``(i, j)`` of the cell at ``(y, x)`` into output ``(y + i - 1, x + j - 1)``, so output
    ``(y, x)`` sums ``W[:, :, i', j'] f(y + i' - 1, x + j' - 1)`` over the taps -- the
    convolution. On this project's CPU the product and the fold took about half the time of
    ``conv2d`` on MobileNetV2's 10 x 10 map of 1280 channels (bench figure 1d).
    """
    return weight.flip(2, 3).permute(0, 2, 3, 1).reshape(-1, weight.shape[1]).contiguous()


def conv3x3_by_matrix(features: Tensor, matrix: Tensor, bias: Tensor) -> Tensor:
    """``conv2d(features, weight, bias, padding=1)`` for ``matrix = conv3x3_matrix(weight)``:
    ``(B, C, H, W)`` features, ``(O*9, C)`` matrix, ``(O,)`` bias -> ``(B, O, H, W)``."""
    b, c, h, w = features.shape
    taps = matrix @ features.reshape(b, c, h * w)  # (B, O*9, H*W): each filter tap at each cell
    return nn.functional.fold(taps, (h, w), 3, padding=1) + bias.view(1, -1, 1, 1)


class PixelConv(nn.Module):
    """A backbone's first convolution run on raw pixels (``fused``): ``(B, 3, H, W)`` uint8 ->
    what ``conv`` gives on the ImageNet-normalised, zero-padded input ``(x / 255 - mean) / std``.

    The normalisation is affine per channel, so it folds into the filters, ``w / (255 std)``,
    and the bias, ``b - sum(w mean / std)``. Zero padding of the normalised input is the pixel
    value ``255 mean``: it is written around the float copy the pixels are converted into, and
    the convolution runs unpadded. One pass over the input instead of three (to float, to
    [0, 1], normalised).
    """

    def __init__(self, conv: nn.Conv2d, mean: Tensor, std: Tensor):
        super().__init__()
        if not isinstance(conv, nn.Conv2d) or conv.padding_mode != "zeros" or isinstance(conv.padding, str) or conv.in_channels != 3:
            raise ValueError(f"cannot fold the input normalisation into {conv}")
        scale, shift = (1 / (255 * std)).view(1, 3, 1, 1), (mean / std).view(1, 3, 1, 1)
        bias = conv.bias if conv.bias is not None else conv.weight.new_zeros(conv.out_channels)
        self.weight = nn.Parameter(conv.weight * scale, requires_grad=False)
        self.bias = nn.Parameter(bias - (conv.weight * shift).sum((1, 2, 3)), requires_grad=False)
        self.register_buffer("fill", 255 * mean.view(1, 3, 1, 1))
        self.stride, self.padding, self.dilation, self.groups = conv.stride, conv.padding, conv.dilation, conv.groups

    def forward(self, pixels: Tensor) -> Tensor:
        if pixels.dtype != torch.uint8:  # floats in [0, 1] would run, 255 times too dark
            raise TypeError(f"the inference copy takes uint8 pixels, got {pixels.dtype}")
        b, c, h, w = pixels.shape
        (py, px), weight = self.padding, self.weight
        layout = torch.channels_last if weight.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format
        x = torch.empty(b, c, h + 2 * py, w + 2 * px, device=weight.device, memory_format=layout)
        x[:, :, py:py + h, px:px + w] = pixels
        x[:, :, :py], x[:, :, py + h:] = self.fill, self.fill
        x[:, :, :, :px], x[:, :, :, px + w:] = self.fill, self.fill
        return nn.functional.conv2d(x, weight, self.bias, self.stride, 0, self.dilation, self.groups)


def fused(model: nn.Module) -> nn.Module:
    """An inference copy of ``model``, in eval mode and in the weights' memory layout, with each
    batch norm folded into the convolution before it (torch.fx: the module must trace); for an
    ``FCGN``, those of its backbone, the input normalisation folded into the first convolution
    (``PixelConv``: it takes uint8 pixels) and its heads run as one matrix product
    (``conv3x3_matrix``, bench figure 1d).

    The same outputs to float rounding (2e-5 on features up to 6, the shipped model), in about
    0.6x the backbone's CPU time (MobileNetV2, one 320 px image, 2 threads: 13.6 against 22.5 ms,
    bench figure 1a). The copy is a snapshot: weights changed later are not in it.
    """
    with warnings.catch_warnings():  # torch.utils.mkldnn, which it imports, calls a deprecated torch.jit API
        warnings.simplefilter("ignore", DeprecationWarning)
        from torch.fx.experimental.optimization import fuse
    net = copy.deepcopy(model).eval()
    conv = next((p for p in net.parameters() if p.ndim == 4), None)
    layout = torch.channels_last if conv is not None and conv.is_contiguous(memory_format=torch.channels_last) \
        else torch.contiguous_format
    if not isinstance(net, FCGN):  # a verifier (verify.py); a test's stand-in without batch norm, as it is
        has_norm = any(isinstance(m, nn.BatchNorm2d) for m in net.modules())
        return (fuse(net) if has_norm else net).to(memory_format=layout)
    backbone = fuse(net.backbone)
    # The input's one user is the first convolution (conv1, features.0.0): it normalises.
    (user,) = next(n for n in backbone.graph.nodes if n.op == "placeholder").users
    parent, _, name = user.target.rpartition(".")
    with torch.no_grad():
        setattr(backbone.get_submodule(parent), name, PixelConv(backbone.get_submodule(user.target), net.mean, net.std))
        net.heads_matrix = conv3x3_matrix(torch.cat([net.reg_head.weight, net.cls_head.weight]))
        net.heads_bias = torch.cat([net.reg_head.bias, net.cls_head.bias])
    net.backbone = backbone.to(memory_format=layout)
    net.mean = net.std = None
    return net


def load_imagenet(backbone_or_model: nn.Module, path: str | Path) -> None:
    """Load a torchvision ImageNet state dict file into a backbone (or an FCGN's backbone).

    The classification head (``classifier.*`` / ``fc.*``) is dropped; every other key must
    match exactly (``strict=True``). A missing file raises ``FileNotFoundError``; a file for
    another architecture raises ``ValueError`` naming the file, the architecture and a few
    offending keys.
    """
    backbone = backbone_or_model.backbone if isinstance(backbone_or_model, FCGN) else backbone_or_model
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ImageNet weights for {backbone.arch} not found: {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict):
        raise ValueError(f"{path} holds a {type(state).__name__}, not a state dict")
    state = {key: value for key, value in state.items() if not key.startswith(IMAGENET_HEAD_PREFIXES)}
    try:
        backbone.load_state_dict(state, strict=True)
    except RuntimeError as error:
        expected = backbone.state_dict()
        missing = [key for key in expected if key not in state]
        unexpected = [key for key in state if key not in expected]
        wrong_shape = [key for key in state if key in expected and state[key].shape != expected[key].shape]
        problems = [
            f"{len(keys)} {label} (e.g. {', '.join(keys[:3])})"
            for label, keys in (("missing", missing), ("unexpected", unexpected), ("wrong-shape", wrong_shape))
            if keys
        ]
        raise ValueError(f"{path} is not an ImageNet {backbone.arch} state dict: {'; '.join(problems)}") from error
