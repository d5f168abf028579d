"""Frozen tree policies: acting, explaining, editing, exporting, and their validated JSON files."""

from cqi.core.lazy import submodules
from cqi.policy.io import load_policy, save_policy
from cqi.policy.tree_policy import Explanation, Step, TreePolicy

__all__ = ["Explanation", "Step", "TreePolicy", "load_policy", "save_policy"]

__getattr__ = submodules("cqi.policy")  # (its other modules: imported on first use)
