"""Pictures of tree policies with matplotlib alone (no Graphviz, no pyplot state).

Every function returns a :class:`matplotlib.figure.Figure` built without ``pyplot``, so it works
headless (any backend, ``Agg`` included) and nothing stays open; saving (``fig.savefig``) is the
caller's job. Actions have the same colours everywhere (``cqi.policy.export.ACTION_COLOURS``), in the
DOT export too.

- ``plot_tree``: the tree, boxes and edges, leaves coloured by action.
- ``plot_partition``: the regions of two features, the others fixed, coloured by action;
  exact (computed from the thresholds, not sampled).
- ``plot_action_map``: for RobotNav, the action in every position of the world, for polar and
  cartesian observations alike.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib import patheffects
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch, Rectangle
from numba import njit

from cqi.envs.robotnav import (
    CARTESIAN_NAMES,
    FIXED_HOLE,
    FLAG_NAME,
    GOAL_RADIUS,
    GOAL_X,
    GOAL_Y,
    HOLE_RADIUS,
    POLAR_NAMES,
    START_HIGH,
    WORLD,
    observe,
)
from cqi.policy.export import action_colour, node_label, preorder

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from cqi.policy.tree_policy import TreePolicy

MAX_INCHES = 60.0
GOAL_COLOUR = "#3caa50"
HOLE_COLOUR = "#28282d"


def _axes(ax: Axes | None, figsize: tuple[float, float]) -> tuple[Figure, Axes]:
    """The given axes and their figure, or a new figure with one axes."""
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot()


def _action_legend(ax: Axes, policy: TreePolicy, **kwargs: Any) -> None:
    """One coloured patch per action, all of them (an action no leaf takes is worth seeing)."""
    handles = [
        Patch(facecolor=action_colour(a), edgecolor="k", label=name) for a, name in enumerate(policy.action_names)
    ]
    ax.legend(handles=handles, title="action", **kwargs)


def tree_layout(policy: TreePolicy) -> tuple[np.ndarray, np.ndarray]:
    """x and y of every node: leaves one unit apart, left to right; a branch centred over its
    children; y is minus the depth."""
    x = np.zeros(policy.n_nodes)
    y = np.zeros(policy.n_nodes)
    order = preorder(policy)
    next_leaf = 0
    for node in order:  # pre-order meets the leaves left to right
        if policy.feature[node] >= 0:
            for child in (policy.children_left[node], policy.children_right[node]):
                y[child] = y[node] - 1
        else:
            x[node] = next_leaf
            next_leaf += 1
    for node in reversed(order):  # children before parents
        if policy.feature[node] >= 0:
            x[node] = (x[policy.children_left[node]] + x[policy.children_right[node]]) / 2
    return x, y


def plot_tree(
    policy: TreePolicy,
    *,
    show_q: bool = False,
    show_visits: bool = False,
    show_ids: bool = False,
    decimals: int = 3,
    ax: Axes | None = None,
    title: str | None = None,
) -> Figure:
    """The tree drawn with matplotlib: each node a box holding its label (``cqi.policy.export.node_label``),
    leaves filled with their action's colour, edges labelled ``true`` / ``false``, a legend of
    actions. One text per node, one line and one text per edge."""
    x, y = tree_layout(policy)
    # About 1.7 inches per leaf and 1.1 per level, within what an image viewer can open (a very
    # large tree gets crowded: Graphviz, through to_dot, lays those out better).
    width = min(MAX_INCHES, max(6.0, 1.7 * policy.n_leaves * (1.6 if show_q else 1.0)))
    fig, ax = _axes(ax, (width, min(MAX_INCHES, max(3.0, 1.1 * (policy.depth + 1) + 0.8))))
    for node in preorder(policy):
        label = node_label(
            policy, node, show_q=show_q, show_visits=show_visits, decimals=decimals, show_id=show_ids, sep="\n"
        )
        if policy.feature[node] >= 0:
            box = dict(boxstyle="square,pad=0.4", facecolor="white", edgecolor="0.3")
            for child, edge in ((policy.children_left[node], "true"), (policy.children_right[node], "false")):
                ax.plot([x[node], x[child]], [y[node], y[child]], color="0.5", linewidth=1, zorder=1)
                mid_x, mid_y = (x[node] + x[child]) / 2, (y[node] + y[child]) / 2
                ax.text(mid_x, mid_y, edge, ha="center", va="center", fontsize=7, color="0.35", zorder=2)
        else:
            box = dict(boxstyle="round,pad=0.4", facecolor=action_colour(policy.action[node]), edgecolor="0.3")
        ax.text(x[node], y[node], label, ha="center", va="center", fontsize=8, bbox=box, zorder=3)
    ax.set_xlim(x.min() - 0.7, x.max() + 0.7)
    ax.set_ylim(y.min() - 0.6, 0.6)
    ax.set_axis_off()
    _action_legend(ax, policy, loc="upper left", fontsize=8)
    leaves = "leaf" if policy.n_leaves == 1 else "leaves"
    ax.set_title(title or f"Decision-tree policy: {policy.n_nodes} nodes, {policy.n_leaves} {leaves}")
    return fig


def feature_index(policy: TreePolicy, feature: int | str) -> int:
    """A feature given by index or name, checked."""
    if isinstance(feature, str):
        if feature in policy.feature_names:
            return policy.feature_names.index(feature)
        raise ValueError(f"feature {feature!r} is not one of this policy's: {', '.join(policy.feature_names)}")
    if isinstance(feature, (bool, np.bool_)) or not isinstance(feature, (int, np.integer)):
        raise ValueError(f"a feature is given by index or name, got {feature!r}")
    if not 0 <= feature < policy.n_features:
        raise ValueError(f"feature {feature} is not in 0..{policy.n_features - 1} ({', '.join(policy.feature_names)})")
    return int(feature)


def partition(
    policy: TreePolicy,
    features: tuple[int, int],
    values: np.ndarray,
    bounds: tuple[tuple[float, float], tuple[float, float]],
) -> list[tuple[tuple[float, float, float, float], int]]:
    """The exact regions of the plane of two features (the others at ``values``) that reach
    each leaf: ``((x0, x1, y0, y1), leaf)`` for every non-empty rectangle within ``bounds``."""
    fx, fy = features
    (x0, x1), (y0, y1) = bounds
    out = []
    stack = [(0, x0, x1, y0, y1)]
    while stack:
        node, a, b, c, d = stack.pop()
        if policy.feature[node] < 0:
            out.append(((a, b, c, d), node))
            continue
        f, t = policy.feature[node], policy.threshold[node]
        left, right = int(policy.children_left[node]), int(policy.children_right[node])
        if f == fx:
            stack += [(left, a, min(b, t), c, d), (right, max(a, t), b, c, d)]
        elif f == fy:
            stack += [(left, a, b, c, min(d, t)), (right, a, b, max(c, t), d)]
        else:
            stack.append((left if values[f] < t else right, a, b, c, d))
    return [(rect, leaf) for rect, leaf in out if rect[0] < rect[1] and rect[2] < rect[3]]


def default_bounds(policy: TreePolicy, feature: int) -> tuple[float, float]:
    """The range of a feature's thresholds widened by 10% on each side (by 1 or 10% of it if it
    has one threshold; 0..1 if none), so that every region shows."""
    ts = policy.threshold[policy.feature == feature]
    if len(ts) == 0:
        return 0.0, 1.0
    lo, hi = float(ts.min()), float(ts.max())
    pad = 0.1 * (hi - lo) if hi > lo else max(1.0, abs(lo) * 0.1)
    return lo - pad, hi + pad


def is_robotnav_cartesian(policy: TreePolicy, features: tuple[int, int]) -> bool:
    """Whether the two features are the agent's position in a cartesian RobotNav observation."""
    return features == (0, 1) and policy.feature_names[:4] == CARTESIAN_NAMES


def _draw_world(ax: Axes, hole: Sequence[float], start: bool = True) -> None:
    """RobotNav's goal and hole discs (and the dashed start square, labelled) over a plot in world coordinates."""
    ax.add_patch(Circle((GOAL_X, GOAL_Y), GOAL_RADIUS, facecolor=GOAL_COLOUR, edgecolor="k", zorder=3))
    ax.add_patch(Circle(tuple(hole), HOLE_RADIUS, facecolor=HOLE_COLOUR, edgecolor="k", zorder=3))
    ax.text(GOAL_X, GOAL_Y, "goal", ha="center", va="center", color="white", fontsize=8, zorder=4)
    ax.text(hole[0], hole[1], "hole", ha="center", va="center", color="white", fontsize=9, zorder=4)
    if start:
        square = Rectangle((0, 0), START_HIGH, START_HIGH, fill=False, linestyle="--", edgecolor="k", zorder=3)
        ax.add_patch(square)
        halo = [patheffects.withStroke(linewidth=2.5, foreground="white")]  # (readable over any action's colour)
        ax.text(
            START_HIGH / 2, START_HIGH / 2, "start", ha="center", va="center", fontsize=8, zorder=4, path_effects=halo
        )


def plot_partition(
    policy: TreePolicy,
    features: Sequence[int | str] = (0, 1),
    *,
    fixed: Mapping[int | str, float] | None = None,
    bounds: Sequence[Sequence[float]] | None = None,
    show_ids: bool = True,
    world: bool | None = None,
    ax: Axes | None = None,
    title: str | None = None,
) -> Figure:
    """How the policy partitions the plane of two ``features`` (indices or names): one rectangle
    per region, coloured by the action of its leaf (labelled with the leaf id when
    ``show_ids``). Every other feature is held at its value in ``fixed`` (by index or name;
    all must be given). ``bounds``: ``((x_lo, x_hi), (y_lo, y_hi))``, by default the range of
    each feature's thresholds, widened.

    ``world`` (default: whether the features are x and y of a cartesian RobotNav observation)
    draws RobotNav's goal, its hole (centre from the fixed ``hole_x``, ``hole_y``) and the start
    square, over ``[0, 10]^2`` unless ``bounds`` say otherwise.
    """
    if len(features) != 2:
        raise ValueError(f"give two features to plot against each other, got {len(features)}")
    fx, fy = (feature_index(policy, f) for f in features)
    if fx == fy:
        raise ValueError(f"the two features must differ, got {policy.feature_names[fx]!r} twice")
    values = np.zeros(policy.n_features)
    given = {feature_index(policy, f): float(v) for f, v in (fixed or {}).items()}
    missing = [policy.feature_names[f] for f in range(policy.n_features) if f not in (fx, fy) and f not in given]
    if missing:
        example = ", ".join(f"{name}=..." for name in missing)
        raise ValueError(
            f"give a fixed value to every other feature: missing {', '.join(missing)} (fixed={{{example}}})"
        )
    for f, v in given.items():
        if not np.isfinite(v):
            raise ValueError(f"fixed value of {policy.feature_names[f]} must be finite, got {v}")
        values[f] = v
    world = is_robotnav_cartesian(policy, (fx, fy)) if world is None else world
    if bounds is None:
        bounds = ((0.0, WORLD), (0.0, WORLD)) if world else (default_bounds(policy, fx), default_bounds(policy, fy))
    box = tuple((float(lo), float(hi)) for lo, hi in bounds)
    if len(box) != 2 or not all(np.isfinite(b).all() and b[0] < b[1] for b in box):
        raise ValueError(f"bounds must be ((x_lo, x_hi), (y_lo, y_hi)) with finite lo < hi, got {bounds}")
    fig, ax = _axes(ax, (6.4, 5.6))
    for (x0, x1, y0, y1), leaf in partition(policy, (fx, fy), values, box):
        colour = action_colour(policy.action[leaf])
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=colour, edgecolor="white", linewidth=0.8))
        if show_ids:
            ax.text((x0 + x1) / 2, (y0 + y1) / 2, str(leaf), ha="center", va="center", fontsize=7, color="0.15")
    if world:
        _draw_world(ax, (values[2], values[3]))
        ax.set_aspect("equal")
    ax.set_xlim(*box[0])
    ax.set_ylim(*box[1])
    ax.set_xlabel(policy.feature_names[fx])
    ax.set_ylabel(policy.feature_names[fy])
    _action_legend(ax, policy, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    others = ", ".join(f"{policy.feature_names[f]}={values[f]:g}" for f in sorted(given) if f not in (fx, fy))
    default = f"Policy regions over {policy.feature_names[fx]} and {policy.feature_names[fy]}"
    ax.set_title(title or default + (f"\n({others})" if others else ""), fontsize=11)
    return fig


def is_robotnav_features(names: Sequence[str]) -> bool:
    """Whether feature names are RobotNav's (polar or cartesian, with or without the flag)."""
    return list(names[:4]) in (POLAR_NAMES, CARTESIAN_NAMES)


def robotnav_observation_kind(policy: TreePolicy, polar: bool | None, past_flag: bool | None) -> tuple[bool, bool]:
    """``polar`` and ``past_flag`` of a RobotNav policy, read from its feature names unless given."""
    names = policy.feature_names
    if polar is None:
        if names[:4] == POLAR_NAMES:
            polar = True
        elif names[:4] == CARTESIAN_NAMES:
            polar = False
        else:
            raise ValueError(
                f"the policy's features {names} are not RobotNav's ({POLAR_NAMES} or {CARTESIAN_NAMES}); "
                "give polar=True/False (and past_flag) if it was trained on RobotNav"
            )
    if past_flag is None:
        past_flag = len(names) == 5 and names[4] == FLAG_NAME
    if policy.n_features != 4 + past_flag:
        raise ValueError(
            f"a RobotNav observation has {4 + past_flag} features (past_flag={past_flag}), "
            f"the policy expects {policy.n_features}"
        )
    return bool(polar), bool(past_flag)


@njit(cache=True)
def observe_grid(centres, hole_x, hole_y, polar, past_flag, out):
    """RobotNav's observation at every (x, y) of ``centres x centres``, y major, into ``out``."""
    state = np.array([0.0, 0.0, hole_x, hole_y])
    i = 0
    for y in centres:
        for x in centres:
            state[0] = x
            state[1] = y
            observe(state, polar, past_flag, out[i])
            i += 1


def world_actions(
    policy: TreePolicy, hole: Sequence[float], polar: bool, past_flag: bool, resolution: int
) -> np.ndarray:
    """The policy's action at the centre of every cell of a ``resolution x resolution`` grid over
    the world, row 0 at y = 0, from the observation RobotNav gives there (float32, as the
    environment does)."""
    centres = (np.arange(resolution) + 0.5) * WORLD / resolution
    obs = np.empty((resolution * resolution, 4 + past_flag), dtype=np.float32)
    observe_grid(centres, float(hole[0]), float(hole[1]), polar, past_flag, obs)
    actions, _ = policy.predict(obs)
    return actions.reshape(resolution, resolution)


def plot_action_map(
    policy: TreePolicy,
    *,
    hole: Sequence[float] = FIXED_HOLE,
    polar: bool | None = None,
    past_flag: bool | None = None,
    resolution: int = 200,
    ax: Axes | None = None,
    title: str | None = None,
) -> Figure:
    """What a RobotNav policy does in every position of the world ``[0, 10]^2``: each cell
    coloured by the action the policy takes on the observation the environment would give there
    (``cqi.envs.robotnav.observe``), with the goal, the hole (centre ``hole``) and the start
    square drawn. Works for polar and cartesian observations; ``polar`` and ``past_flag`` are
    read from the feature names unless given."""
    polar, past_flag = robotnav_observation_kind(policy, polar, past_flag)
    if isinstance(resolution, bool) or not isinstance(resolution, int) or not 2 <= resolution <= 2000:
        raise ValueError(f"resolution must be an integer in [2, 2000], got {resolution!r}")
    hole = tuple(float(h) for h in hole)
    if len(hole) != 2 or not np.isfinite(hole).all():
        raise ValueError(f"hole must be the (x, y) of the hole's centre, got {hole}")
    grid = world_actions(policy, hole, polar, past_flag, resolution)
    fig, ax = _axes(ax, (6.4, 5.6))
    colours = ListedColormap([action_colour(a) for a in range(policy.n_actions)])
    ax.imshow(
        grid,
        origin="lower",
        extent=(0.0, WORLD, 0.0, WORLD),
        cmap=colours,
        vmin=-0.5,
        vmax=policy.n_actions - 0.5,
        interpolation="nearest",
    )
    _draw_world(ax, hole)
    ax.set_xlim(0.0, WORLD)
    ax.set_ylim(0.0, WORLD)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    _action_legend(ax, policy, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    kind = "polar" if polar else "cartesian"
    ax.set_title(title or f"Action in each position ({kind} observations, hole at ({hole[0]:g}, {hole[1]:g}))")
    return fig
