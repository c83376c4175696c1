import pytest
import torch

from grasp_viz.anchors import AnchorConfig, default_angles


def test_default_angles_are_the_papers():
    assert default_angles(6) == pytest.approx((75, 45, 15, -15, -45, -75))
    assert default_angles(4) == pytest.approx((67.5, 22.5, -22.5, -67.5))
    assert AnchorConfig().angles == pytest.approx((75, 45, 15, -15, -45, -75))


def test_anchor_grid_order_and_values():
    config = AnchorConfig()
    a = config.anchors((10, 10))
    assert a.shape == (600, 5) and a.dtype == torch.float32
    # anchor (row * W + col) * k + j: row 2, col 7, angle index 4 (-45 deg)
    assert a[(2 * 10 + 7) * 6 + 4].tolist() == pytest.approx([7.5 * 32, 2.5 * 32, 54, 54, -45])
    assert a[0].tolist() == pytest.approx([16, 16, 54, 54, 75])
    assert a[-1].tolist() == pytest.approx([304, 304, 54, 54, -75])


def test_the_table_built_once_per_grid_is_handed_out_as_copies():
    config = AnchorConfig(size=48.0)
    first = config.anchors((10, 10))
    first[:, 2] = 0.0  # a caller writing into its anchors must not change the next caller's
    again = config.anchors([10, 10])  # a list names the same grid
    assert again[0].tolist() == pytest.approx([16, 16, 48, 48, 75])
    assert config.anchors((2, 3)).shape == (36, 5)  # another grid, another table
    assert AnchorConfig(size=54.0).anchors((10, 10))[0, 2] == 54  # another config, another table


def test_anchor_grid_rectangular_is_width_by_height():
    a = AnchorConfig(size=48, angles=default_angles(4)).anchors((15, 20))  # 640 x 480 input
    assert a.shape == (15 * 20 * 4, 5)
    assert a[:, 0].max() == pytest.approx(624) and a[:, 1].max() == pytest.approx(464)
    assert a[1 * 4, :2].tolist() == pytest.approx([48, 16])  # second cell: next column


@pytest.mark.parametrize("x, col", [(0, 0), (0.1, 0), (31.9, 0), (32, 0), (32.01, 1), (319.99, 9), (320, 9)])
def test_ceil_rule_cells(x, col):
    cell, inside = AnchorConfig().cell_of(torch.tensor([[x, 100.0]]), (10, 10))
    assert inside.item()
    assert cell.item() == 3 * 10 + col  # y = 100 -> ceil(3.125) - 1 = 3


def test_points_outside_the_grid_have_no_cell():
    _, inside = AnchorConfig().cell_of(torch.tensor([[-1.0, 5], [5, 320.5], [330, 5]]), (10, 10))
    assert inside.tolist() == [False, False, False]


def test_turned_anchors_put_the_commonest_cornell_angles_at_bin_centres():
    from grasp_viz.matching import assign

    assert default_angles(6, 15.0) == pytest.approx((-90, 60, 30, 0, -30, -60))
    gts = torch.tensor([[160.0, 160, 40, 20, 0.0], [160.0, 160, 40, 20, -90.0], [100.0, 100, 40, 20, 89.0]])
    for offset, expected in ((0.0, [15.0, 15.0, 14.0]), (15.0, [0.0, 0.0, 1.0])):
        config = AnchorConfig(angles=default_angles(6, offset))
        anchors = config.anchors((10, 10))
        won = assign(gts, (10, 10), config)
        diffs = (anchors[won, 4] - gts[:, 4] + 90) % 180 - 90
        assert diffs.abs().tolist() == pytest.approx(expected)  # paper: on a border (15 = 90/k); turned: centred
