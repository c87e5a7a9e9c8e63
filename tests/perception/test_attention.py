import math

import numpy as np
import pytest
import torch

from common.errors import ConfigError
from drone_agent.perception.attention import attention_map
from drone_agent.perception.crops import cell_centres, expand_square

torch.set_num_threads(1)


@pytest.mark.parametrize(
    "box, alpha_e, size, sigma_scale",
    [
        ((100.0, 50.0, 120.0, 90.0), 2.0, 16, (0.5, 0.5)),   # tall person
        ((10.0, 10.0, 50.0, 22.0), 1.5, 8, (0.3, 0.8)),      # lying person, anisotropic sigma
        ((0.0, 0.0, 8.0, 8.0), 3.0, 12, (1.0, 1.0)),
    ],
)
def test_one_inside_gaussian_outside(box, alpha_e, size, sigma_scale):
    xyxy = torch.tensor([box])
    square = expand_square(xyxy, alpha_e)
    a = attention_map(xyxy, square, size, sigma_scale)[0, 0].numpy()
    xs, ys = cell_centres(square, size)
    xs, ys = xs[0, 0].numpy(), ys[0, :, 0].numpy()
    x0, y0, x1, y1 = box
    cx, cy, sx, sy = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) * sigma_scale[0], (y1 - y0) * sigma_scale[1]
    n_inside = 0
    for r, y in enumerate(ys):
        for c, x in enumerate(xs):
            if x0 <= x <= x1 and y0 <= y <= y1:
                assert a[r, c] == 1.0
                n_inside += 1
            else:
                want = math.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))
                assert a[r, c] == pytest.approx(want, rel=1e-5, abs=1e-7)
                assert a[r, c] < 1.0
    assert 0 < n_inside < size * size


def test_peak_at_centre_and_decreasing_outwards():
    xyxy = torch.tensor([[40.0, 40.0, 44.0, 44.0]])
    square = expand_square(xyxy, 4.0)  # 16 px square, 16 cells of 1 px
    a = attention_map(xyxy, square, 16)[0, 0].numpy()
    peak_rows, peak_cols = np.nonzero(a == a.max())
    assert set(peak_rows) <= {6, 7, 8, 9} and set(peak_cols) <= {6, 7, 8, 9}
    row = a[7]
    assert np.all(np.diff(row[:7]) > 0) and np.all(np.diff(row[9:]) < 0)


def test_empty_and_bad_sigma():
    assert attention_map(torch.zeros((0, 4)), torch.zeros((0, 4)), 8).shape == (0, 1, 8, 8)
    with pytest.raises(ConfigError):
        attention_map(torch.zeros((1, 4)), torch.zeros((1, 4)), 8, (0.0, 1.0))
