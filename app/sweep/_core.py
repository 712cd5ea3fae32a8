"""Everything the sweep takes from the core, imported in this one place.

The core is being reorganised (issue 10: ``app.controller`` becomes ``app.control``, PushProfile moves
to ``app.sim``, load_or_learn to ``app.cmp.store``, reference_from_cmp to ``app.control``); when it
lands, only these lines change.
"""

from __future__ import annotations

from app.controller import VARIANTS, VFT_TRANSLATIONS, ControllerConfig, ExpectedTorque, Gains, variant_switches
from app.experiment import Episode, PushProfile, metrics, reference_from_cmp, run_episode
from app.learning import cmp_filename, load_or_learn  # cmp_filename: where the tests store a CMP
from app.robot import ARMS, RobotConfig

__all__ = [
    "ARMS",
    "VARIANTS",
    "VFT_TRANSLATIONS",
    "ControllerConfig",
    "Episode",
    "ExpectedTorque",
    "Gains",
    "PushProfile",
    "RobotConfig",
    "cmp_filename",
    "load_or_learn",
    "metrics",
    "reference_from_cmp",
    "run_episode",
    "variant_switches",
]
