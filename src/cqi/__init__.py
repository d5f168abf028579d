"""cqi: interpretable decision-tree policies learnt by reinforcement learning.

The heart is Conservative Q-Improvement (Roth et al. 2019): Q-learning whose state abstraction
is a binary decision tree that grows only when a split would improve the policy.
"""

from cqi.core.numba_cache import drop_stale_cache

drop_stale_cache()  # before any kernel module is imported

from cqi import envs  # registers the cqi/ environments
from cqi.errors import PolicyFormatError
from cqi.learners.base import load_learner
from cqi.learners.cqi import CQI, CQIConfig
from cqi.learners.pyeatt import Pyeatt, PyeattConfig
from cqi.policy import TreePolicy, load_policy, save_policy
from cqi.tailor.distill import Distillation, distill
from cqi.tailor.procedure import Outcome, Procedure, train
from cqi.training.callbacks import Callback, EpisodeLog, Progress, SplitSnapshots
from cqi.training.evaluation import evaluate
from cqi.training.keep_best import KeepBest
from cqi.training.records import Evaluation
from cqi.training.schedules import ConstantSchedule, LinearSchedule, Schedule
from cqi.version import __version__

__all__ = [
    "CQI",
    "CQIConfig",
    "Callback",
    "ConstantSchedule",
    "Distillation",
    "EpisodeLog",
    "Evaluation",
    "KeepBest",
    "LinearSchedule",
    "Outcome",
    "PolicyFormatError",
    "Procedure",
    "Progress",
    "Pyeatt",
    "PyeattConfig",
    "Schedule",
    "SplitSnapshots",
    "TreePolicy",
    "__version__",
    "distill",
    "envs",
    "evaluate",
    "load_learner",
    "load_policy",
    "save_policy",
    "train",
]
