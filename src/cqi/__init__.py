"""cqi: interpretable decision-tree policies learnt by reinforcement learning.

The heart is Conservative Q-Improvement (Roth et al. 2019): Q-learning whose state abstraction
is a binary decision tree that grows only when a split would improve the policy.
"""

from cqi._numba_cache import drop_stale_cache

drop_stale_cache()  # before any kernel module is imported

from cqi import envs  # registers the cqi/ environments
from cqi.callbacks import Callback, EpisodeLog, Progress, SplitSnapshots
from cqi.checkpoints import load_learner
from cqi.errors import PolicyFormatError
from cqi.io import load_policy, save_policy
from cqi.learners.cqi import CQI, CQIConfig
from cqi.learners.pyeatt import Pyeatt, PyeattConfig
from cqi.policy import TreePolicy
from cqi.schedules import ConstantSchedule, LinearSchedule, Schedule
from cqi.training import Evaluation, evaluate

__version__ = "0.1.0"

__all__ = [
    "CQI",
    "CQIConfig",
    "Callback",
    "ConstantSchedule",
    "EpisodeLog",
    "Evaluation",
    "LinearSchedule",
    "PolicyFormatError",
    "Progress",
    "Pyeatt",
    "PyeattConfig",
    "Schedule",
    "SplitSnapshots",
    "TreePolicy",
    "envs",
    "evaluate",
    "load_learner",
    "load_policy",
    "save_policy",
]
