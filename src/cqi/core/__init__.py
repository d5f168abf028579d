"""The bottom layer: the tree as flat arrays (one layout table), compiled views and routing."""

from cqi.core.lazy import submodules

__getattr__ = submodules("cqi.core")  # (its other modules: imported on first use)
