"""Pictures of policies: the tree without Graphviz, the partition of two features, RobotNav's
action map; what is drawn, not only that something is."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
from matplotlib.colors import to_hex
from matplotlib.patches import Circle, Rectangle

from cqi import TreePolicy
from cqi.envs.robotnav import CARTESIAN_NAMES, FLAG_NAME, POLAR_NAMES
from cqi.plots.tree import partition, plot_action_map, plot_partition, plot_tree
from cqi.policy.export import action_colour

PNG = b"\x89PNG\r\n\x1a\n"


def two_features() -> TreePolicy:
    """x0 < 0.5: (x1 < 0.25: a | b) | c, plus a third feature x2 that only node 4 tests."""
    return TreePolicy(
        feature=[0, 1, 2, -1, -1, -1, -1],
        threshold=[0.5, 0.25, 0.5, 0, 0, 0, 0],
        children_left=[1, 3, 5, -1, -1, -1, -1],
        children_right=[2, 4, 6, -1, -1, -1, -1],
        q=np.zeros((7, 3)),
        action=[-1, -1, -1, 0, 1, 2, 0],
        feature_names=["x0", "x1", "x2"],
        action_names=["a", "b", "c"],
    )


def rectangles(ax) -> list[Rectangle]:
    return [p for p in ax.patches if type(p) is Rectangle]


def test_tree_picture_has_a_box_per_node_and_a_line_per_edge(tmp_path):
    policy = two_features()
    fig = plot_tree(policy, show_ids=True, show_q=True)
    (ax,) = fig.axes
    boxes = [t for t in ax.texts if t.get_bbox_patch() is not None]
    assert len(boxes) == policy.n_nodes and len(ax.lines) == policy.n_nodes - 1
    assert sorted(t.get_text() for t in ax.texts if t.get_bbox_patch() is None) == ["false"] * 3 + ["true"] * 3
    leaf_colours = {t.get_text().split("\n")[0]: to_hex(t.get_bbox_patch().get_facecolor()) for t in boxes}
    assert leaf_colours["[4] action: b"] == action_colour(1) and leaf_colours["[0] x0 < 0.500"] == "#ffffff"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["a", "b", "c"]
    assert ax.get_title() == "Decision-tree policy: 7 nodes, 4 leaves"
    fig.savefig(tmp_path / "tree.png")
    assert (tmp_path / "tree.png").read_bytes()[:8] == PNG


def test_partition_regions_are_exact():
    policy = two_features()
    regions = partition(policy, (0, 1), np.array([0.0, 0.0, 0.7]), ((0.0, 1.0), (0.0, 1.0)))
    assert sorted(regions, key=lambda r: r[1]) == [
        ((0.0, 0.5, 0.0, 0.25), 3),
        ((0.0, 0.5, 0.25, 1.0), 4),
        ((0.5, 1.0, 0.0, 1.0), 6),  # x2 = 0.7 >= 0.5: node 2 goes right
    ]
    rng = np.random.default_rng(0)
    regions = partition(policy, (0, 1), np.array([0, 0, 0.2]), ((-1, 2), (-1, 2)))
    for x, y in rng.uniform(-1.0, 2.0, size=(500, 2)):
        inside = [leaf for (x0, x1, y0, y1), leaf in regions if x0 <= x < x1 and y0 <= y < y1]
        assert inside == [policy.leaf(np.array([x, y, 0.2]))]
    # Bounds that cut a region off leave it out.
    assert [leaf for _, leaf in partition(policy, (0, 1), np.zeros(3), ((0.6, 1.0), (0.0, 1.0)))] == [5]


def test_partition_picture(tmp_path):
    policy = two_features()
    fig = plot_partition(policy, ("x0", 1), fixed={"x2": 0.2}, bounds=((0, 1), (0, 1)))
    (ax,) = fig.axes
    rects = rectangles(ax)
    assert len(rects) == 3 and len(ax.patches) == 3
    assert sorted(to_hex(r.get_facecolor()) for r in rects) == sorted(action_colour(a) for a in (0, 1, 2))
    assert ax.get_xlabel() == "x0" and ax.get_ylabel() == "x1" and "x2=0.2" in ax.get_title()
    assert sorted(t.get_text() for t in ax.texts) == ["3", "4", "5"]
    fig.savefig(tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:8] == PNG
    default = plot_partition(policy, (0, 1), fixed={2: 0.9}).axes[0]
    assert default.get_xlim() == pytest.approx((0.5 - 1, 0.5 + 1))  # a single threshold: 1 on either side
    assert default.get_ylim() == pytest.approx((0.25 - 1, 0.25 + 1))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(features=(0, 1)), r"missing x2 \(fixed=\{x2=...\}\)"),
        (dict(features=(0, 0), fixed={2: 0}), "must differ"),
        (dict(features=(0,)), "two features"),
        (dict(features=("x0", "z"), fixed={2: 0}), "feature 'z' is not one of"),
        (dict(features=(0, 5), fixed={2: 0}), "not in 0..2"),
        (dict(features=(0, 1), fixed={2: np.nan}), "must be finite"),
        (dict(features=(0, 1), fixed={2: 0}, bounds=((1, 0), (0, 1))), "finite lo < hi"),
    ],
)
def test_partition_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        plot_partition(two_features(), **kwargs)


def cartesian_policy(flag: bool = False) -> TreePolicy:
    """x < 5: (y < 3: toward | right) | left."""
    names = CARTESIAN_NAMES + ([FLAG_NAME] if flag else [])
    return TreePolicy(
        feature=[0, 1, -1, -1, -1],
        threshold=[5.0, 3.0, 0, 0, 0],
        children_left=[1, 3, -1, -1, -1],
        children_right=[2, 4, -1, -1, -1],
        q=np.zeros((5, 3)),
        action=[-1, -1, 2, 0, 1],
        feature_names=names,
        action_names=["toward", "right", "left"],
    )


def test_robotnav_partition_draws_the_world():
    fig = plot_partition(cartesian_policy(), fixed={"hole_x": 4.0, "hole_y": 6.0})
    ax = fig.axes[0]
    discs = [p for p in ax.patches if isinstance(p, Circle)]
    assert sorted((p.center, p.radius) for p in discs) == [((4.0, 6.0), 2.0), ((9.0, 9.0), 1.0)]
    assert len(rectangles(ax)) == 3 + 1  # three regions and the start square
    assert ax.get_xlim() == (0.0, 10.0) and ax.get_ylim() == (0.0, 10.0)
    plain = plot_partition(cartesian_policy(), fixed={"hole_x": 4.0, "hole_y": 6.0}, world=False).axes[0]
    assert not [p for p in plain.patches if isinstance(p, Circle)]


def test_action_map_of_a_cartesian_policy_is_its_partition(tmp_path):
    policy = cartesian_policy()
    fig = plot_action_map(policy, resolution=40)
    ax = fig.axes[0]
    grid = np.asarray(ax.images[0].get_array())
    centres = (np.arange(40) + 0.5) * 10 / 40
    xs, ys = np.meshgrid(centres, centres)  # row 0 is y = 0 (origin="lower")
    expected = np.where(xs < 5, np.where(ys < 3, 0, 1), 2)
    assert grid.shape == (40, 40) and np.array_equal(grid, expected)
    assert len([p for p in ax.patches if isinstance(p, Circle)]) == 2 and "cartesian" in ax.get_title()
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["toward", "right", "left"]
    fig.savefig(tmp_path / "m.png")
    assert (tmp_path / "m.png").read_bytes()[:8] == PNG


def test_action_map_of_a_polar_policy_uses_the_observation_the_env_gives():
    """hole_distance < 3: left, else goal_angle < pi/4: right, else toward."""
    policy = TreePolicy(
        feature=[3, -1, 0, -1, -1],
        threshold=[3.0, 0, np.pi / 4, 0, 0],
        children_left=[1, -1, 3, -1, -1],
        children_right=[2, -1, 4, -1, -1],
        q=np.zeros((5, 3)),
        action=[-1, 2, -1, 1, 0],
        feature_names=POLAR_NAMES,
        action_names=["toward", "right", "left"],
    )
    grid = np.asarray(plot_action_map(policy, hole=(5.0, 5.0), resolution=50).axes[0].images[0].get_array())
    centres = (np.arange(50) + 0.5) * 10 / 50
    xs, ys = np.meshgrid(centres, centres)
    near = np.hypot(xs - 5, ys - 5) < 3
    steep = np.arctan2(9 - ys, 9 - xs) >= np.pi / 4
    expected = np.where(near, 2, np.where(steep, 0, 1))
    differ = grid != expected  # float32 observations may flip cells exactly on a boundary
    assert differ.sum() <= 2 and (grid == 2).sum() > 100 and (grid == 1).sum() > 100


def test_action_map_needs_a_robotnav_policy():
    with pytest.raises(ValueError, match="not RobotNav's"):
        plot_action_map(two_features())
    with pytest.raises(ValueError, match="has 4 features"):
        plot_action_map(cartesian_policy(flag=True), past_flag=False)
    with pytest.raises(ValueError, match="resolution"):
        plot_action_map(cartesian_policy(), resolution=1)
    assert plot_action_map(cartesian_policy(flag=True), resolution=10).axes[0].images  # flag read from the names


def test_the_dashed_start_square_is_labelled_where_it_is_drawn():
    """The action map's dashed square had no legend: it is labelled "start", inside the square."""
    from matplotlib.patches import Rectangle

    ax = plot_action_map(cartesian_policy(), resolution=20).axes[0]
    squares = [p for p in ax.patches if isinstance(p, Rectangle) and p.get_linestyle() == "--"]
    assert len(squares) == 1
    square = squares[0].get_bbox()
    starts = [t for t in ax.texts if t.get_text() == "start"]
    assert len(starts) == 1
    x, y = starts[0].get_position()
    assert square.x0 < x < square.x1 and square.y0 < y < square.y1
