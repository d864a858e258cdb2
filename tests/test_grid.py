import pytest
import torch

from torchmap.model.grid import Grid


def test_centers_flat_order_and_cell_of_roundtrip():
    g = Grid(origin=(-1.0, 2.0), resolution=0.5, shape=(3, 4))
    c = g.centers()
    assert c.shape == (12, 2)
    # cell (i=1, j=2) -> flat 1*4+2 = 6, centre x = -1 + 2.5*0.5, y = 2 + 1.5*0.5
    torch.testing.assert_close(c[6], torch.tensor([0.25, 2.75]), rtol=0, atol=1e-12)
    assert torch.equal(g.cell_of(c), torch.arange(12))


def test_cell_of_outside_and_nan_is_minus_one():
    g = Grid(origin=(0.0, 0.0), resolution=1.0, shape=(2, 2))
    pts = torch.tensor([[-0.1, 0.5], [0.5, 2.0], [2.0, 0.5], [float("nan"), 0.5], [1.999, 1.999]])
    assert g.cell_of(pts).tolist() == [-1, -1, -1, -1, 3]


def test_bad_arguments_name_the_argument():
    with pytest.raises(ValueError, match="resolution"):
        Grid(origin=(0, 0), resolution=0.0, shape=(2, 2))
    with pytest.raises(ValueError, match="shape"):
        Grid(origin=(0, 0), resolution=1.0, shape=(0, 2))
