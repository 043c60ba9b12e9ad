"""The shared sub-sample peak formula: exact on a parabola, inert where there is no peak."""

import numpy as np
import pytest

from oaworkstation.measures.subpixel import parabola_peak_offset, peak_offset_2d


@pytest.mark.parametrize("vertex", [-0.45, -0.2, 0.0, 0.13, 0.4])
def test_vertex_of_a_sampled_parabola_is_exact(vertex):
    f = lambda x: 3.0 - 2.0 * (x - vertex) ** 2  # noqa: E731
    assert parabola_peak_offset(f(-1), f(0), f(1)) == pytest.approx(vertex, abs=1e-12)


def test_no_peak_no_move_and_never_beyond_half_a_sample():
    assert parabola_peak_offset(1.0, 1.0, 1.0) == 0.0  # flat
    assert parabola_peak_offset(2.0, 1.0, 2.0) == 0.0  # a minimum
    assert parabola_peak_offset(0.0, 1.0, 1.0) == pytest.approx(0.5)  # a plateau edge: halfway
    assert parabola_peak_offset(0.0, 1.0, 1.5) == 0.5  # the vertex lies 1.5 samples out: clipped
    assert parabola_peak_offset(1.5, 1.0, 0.0) == -0.5


def test_2d_offsets_per_axis_and_zero_on_the_border():
    yy, xx = np.mgrid[0:7, 0:9]
    vals = -((xx - 4.3) ** 2) - 2.0 * (yy - 2.8) ** 2
    dx, dy = peak_offset_2d(vals, 4, 3)
    assert (dx, dy) == (pytest.approx(0.3), pytest.approx(-0.2))
    assert peak_offset_2d(vals, 0, 3)[0] == 0.0 and peak_offset_2d(vals, 4, 6)[1] == 0.0
