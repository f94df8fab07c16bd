"""Trajectory reckoning (pure: no I/O, no clock): our EKF reckoner, the paper's method, batch replay.

- :class:`Reckoner` (``ekf.py``): the default method, with its pose measurements and lane keeping
  (``pose_updates.py``), history and replay (``history.py``), fused yaw source (``fused.py``) and covariance
  (``covariance.py``); :class:`PaperReckoner` (``paper.py``): eqs. 3.1-3.6.
- Types (``types.py``): :class:`ReckonedState`, :class:`LoopFix`, :class:`LearnedParams`, :class:`FixResult`,
  :class:`ReckonerConfig`.
- ``batch.py``: numpy replay of sample arrays; ``realdrive.py``: evaluation against a ground-truth path.
"""

from obu.reckoning.ekf import Reckoner
from obu.reckoning.paper import PaperConfig, PaperReckoner
from obu.reckoning.types import (
    FixResult,
    FixStatus,
    LearnedParams,
    LoopFix,
    ReckonedState,
    ReckonerConfig,
    YawSource,
)

__all__ = [
    "FixResult",
    "FixStatus",
    "LearnedParams",
    "LoopFix",
    "PaperConfig",
    "PaperReckoner",
    "ReckonedState",
    "Reckoner",
    "ReckonerConfig",
    "YawSource",
]
