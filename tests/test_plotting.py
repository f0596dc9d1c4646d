"""The Fig. 3-6 style plot is a valid PNG of sensible size with both views."""

import struct

import pytest

from service.plotting import plot_result, save_plot
from service.scenario import load_scenario
from service.simulation import simulate


@pytest.fixture(scope="module")
def result():
    return simulate(load_scenario("case1", duration_s=3.0))


def test_png_file(result, tmp_path) -> None:
    out = save_plot(result, tmp_path / "case1.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    assert 800 <= width <= 3000 and 300 <= height <= 2000
    assert 20_000 < len(data) < 5_000_000


def test_figure_content(result) -> None:
    fig = plot_result(result)
    top, side = fig.axes[:2]
    assert "north" in top.get_xlabel() and "(m)" in top.get_xlabel()
    assert "east" in top.get_ylabel() and "altitude" in side.get_ylabel()
    assert "along-track" in side.get_xlabel()
    labels = [t.get_text() for t in top.get_legend().get_texts()]
    assert "reference" in labels and "drone 0" in labels and "formation" in labels
    # Every obstacle is drawn (moving ones twice: at start and end) plus an arrow per mover.
    moving = sum(any(v != 0 for v in o.velocity) for o in result.obstacles)
    assert len(top.patches) == len(result.obstacles) + 2 * moving
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_shape_edges_follow_the_formation() -> None:
    import numpy as np

    from service.plotting import shape_edges

    square = np.array([[1.0, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]])
    assert sorted(shape_edges(square)) == [(0, 1), (0, 3), (1, 2), (2, 3)]  # sides, no diagonals
    two_groups = np.vstack([square, square + np.array([20.0, 0, 0])])
    assert all((i < 4) == (j < 4) for i, j in shape_edges(two_groups))
