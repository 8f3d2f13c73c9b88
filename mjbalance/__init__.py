"""mjbalance: a MuJoCo physics validation suite for Xing & Liu (2011), "Multiple Balance Strategies for Humanoid
Standing Control".

The public names below are the library behind the ``mjbalance`` command: whatever the command does, these do too.
"""

from mjbalance.core.lqr import LqrSolution, solve_lqr
from mjbalance.core.models import BalanceModel, FootGeometry, load_model
from mjbalance.core.pushes import Push, PushProfile, parse_push
from mjbalance.core.sim import LinearFeedback, SimConfig, SimResult, simulate
from mjbalance.errors import MjBalanceError, TableError

__version__ = "0.1.0"

__all__ = [
    "BalanceModel",
    "FootGeometry",
    "LinearFeedback",
    "LqrSolution",
    "MjBalanceError",
    "Push",
    "PushProfile",
    "SimConfig",
    "SimResult",
    "TableError",
    "__version__",
    "load_model",
    "parse_push",
    "simulate",
    "solve_lqr",
]
