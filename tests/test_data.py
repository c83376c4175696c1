import numpy as np
import pytest
import torch

from grasp_viz.data import to_tensor


def test_to_tensor_scales_to_unit_range_and_puts_channels_first():
    image = np.zeros((2, 3, 3), np.uint8)
    image[1, 2] = (255, 51, 0)
    x = to_tensor(image)
    assert x.shape == (3, 2, 3) and x.dtype == torch.float32
    assert x[:, 1, 2].tolist() == pytest.approx([1.0, 0.2, 0.0]) and x.sum().item() == pytest.approx(1.2)


def test_a_batch_comes_out_channels_last_with_each_image_as_alone():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (3, 8, 5, 3), dtype=np.uint8)
    batch = to_tensor(images)
    assert batch.shape == (3, 3, 8, 5)
    assert batch.is_contiguous(memory_format=torch.channels_last)  # no copy before the network
    for image, x in zip(images, batch):
        assert torch.equal(x, to_tensor(image))
