"""The camera's ground footprint as (forward, right) corners (common.geo.footprint_offsets)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.geo import CameraPose, footprint_offsets


@pytest.mark.parametrize("heading_deg", [0.0, 73.0, 200.0])
def test_nadir_footprint_is_the_frame_rectangle_whatever_the_heading(heading_deg) -> None:
    fr = footprint_offsets(CameraPose(5.0, -3.0, 30.0, heading_deg, 90.0, 70.0, 960, 544), heading_deg)
    half_w = 30.0 * math.tan(math.radians(35.0))
    want = np.array([[1, -1], [1, 1], [-1, 1], [-1, -1]]) * [half_w * 544 / 960, half_w]
    np.testing.assert_allclose(fr, want, atol=0.01)


def test_oblique_footprint_is_a_trapezoid_ahead_and_bounded() -> None:
    fr = footprint_offsets(CameraPose(0.0, 0.0, 30.0, 0.0, 60.0, 70.0, 960, 544), 0.0)
    (tl, tr, br, bl) = fr
    assert tl[0] > bl[0] > 0 and tr[1] - tl[1] > br[1] - bl[1] > 0  # far edge ahead and wider
    shallow = footprint_offsets(CameraPose(0.0, 0.0, 30.0, 0.0, 30.0, 70.0, 960, 544), 0.0)
    assert np.all(np.hypot(shallow[:, 0], shallow[:, 1]) <= 4 * 30.0 + 1e-6)  # far corners pulled in


@pytest.mark.parametrize("pose", [CameraPose(0.0, 0.0, 0.0, 0.0, 90.0, 70.0, 960, 544),  # on the ground
                                  CameraPose(0.0, 0.0, 30.0, 0.0, -10.0, 70.0, 960, 544)])  # looking up
def test_no_footprint(pose) -> None:
    assert footprint_offsets(pose, 0.0) is None
