"""Pictures of tree policies and of episodes, with matplotlib alone (see :mod:`cqi.plots.tree`)."""

from cqi.core.lazy import submodules
from cqi.plots.tree import feature_index, plot_action_map, plot_partition, plot_tree, tree_layout

__all__ = ["feature_index", "plot_action_map", "plot_partition", "plot_tree", "tree_layout"]

__getattr__ = submodules("cqi.plots")  # (its other modules: imported on first use)
