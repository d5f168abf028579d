"""Compiled update rules of the learners (CQI, Pyeatt) over the flat buffers, and the one
dispatching entry point every training loop calls."""

from cqi.core.lazy import submodules

__getattr__ = submodules("cqi.rules")  # (its other modules: imported on first use)
