"""The Fig. 3-6 style plot is a valid PNG of sensible size with both views."""

import dataclasses
import math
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
    assert top.get_legend() is None  # the legend is the figure's, outside both views
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "reference" in labels and "drone 0" in labels and "start" in labels
    assert any(label.startswith("formation") for label in labels)
    # Every obstacle is drawn (moving ones twice: at start and end) plus an arrow per mover.
    moving = sum(any(v != 0 for v in o.velocity) for o in result.obstacles)
    assert len(top.patches) == len(result.obstacles) + 2 * moving
    # The side view shows the obstacles too, as footprint x altitude band rectangles.
    assert 1 <= len(side.patches) <= len(result.obstacles) + moving
    # Drones differ by more than colour: line styles and markers.
    drone_lines = [ln for ln in top.get_lines() if ln.get_label().startswith("drone")]
    assert len({(ln.get_linestyle(), ln.get_marker()) for ln in drone_lines}) == len(drone_lines)
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_shape_edges_follow_the_formation() -> None:
    import numpy as np

    from service.plotting import shape_edges

    square = np.array([[1.0, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]])
    assert sorted(shape_edges(square)) == [(0, 1), (0, 3), (1, 2), (2, 3)]  # sides, no diagonals
    two_groups = np.vstack([square, square + np.array([20.0, 0, 0])])
    assert all((i < 4) == (j < 4) for i, j in shape_edges(two_groups))


def test_collisions_are_marked_where_they_begin() -> None:
    import matplotlib.pyplot as plt
    import numpy as np

    from service.plotting import collision_points

    # A run that collides: the penalty method with no half-space backstop and next to no
    # weight on its penalty (with the backstop it crosses without collision).
    sc = load_scenario("crossing", avoidance="penalty-linear", duration_s=20.0,
                       time_budget_s=math.inf)
    sc = dataclasses.replace(sc, mpc=dataclasses.replace(
        sc.mpc, avoidance_params=dataclasses.replace(
            sc.mpc.avoidance_params, penalty_backstop=False, penalty_weight=0.01)))
    run = simulate(sc)
    hits = collision_points(run, r_drone=0.3)
    assert run.metrics["collisions"] > 0
    assert len(hits) == run.metrics["collisions"]  # one mark per collision event
    fig = plot_result(run, r_drone=0.3)
    top = fig.axes[0]
    marks = [ln for ln in top.get_lines() if ln.get_label().startswith("collision")]
    assert len(marks) == 1 and marks[0].get_label() == f"collision ({len(hits)})"
    assert np.allclose(marks[0].get_xydata(), hits[:, :2])
    plt.close(fig)
    safe = simulate(load_scenario("case1", duration_s=3.0))
    assert len(collision_points(safe, r_drone=0.3)) == 0


def test_many_drones_get_a_colour_bar_not_sixteen_legend_entries() -> None:
    import matplotlib.pyplot as plt

    run = simulate(load_scenario("forest", duration_s=1.0))
    fig = plot_result(run, r_drone=0.3)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert not any(label.startswith("drone") for label in labels)
    assert any(ax.get_ylabel() == "drone index" for ax in fig.axes)
    plt.close(fig)
