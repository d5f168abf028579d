"""Tree learners: CQI and, sharing its tree and loops, the Pyeatt Method.

Importing the package imports both, so that ``learner_classes()`` (which finds the subclasses of
``TreeLearner`` that exist) knows them however the package was reached: ``import cqi`` loads the
learners only when first used. Its other modules (``cqi.learners.presets``) load on first use.
"""

from cqi.core.lazy import submodules
from cqi.learners import cqi, pyeatt  # noqa: F401  (the built-in learners, registered by their classes)

__getattr__ = submodules("cqi.learners")
