"""Registration of a template onto a target: the driver, its levels, start and configuration.

=================== =================================================================
module              what it holds
=================== =================================================================
``driver``          :func:`register`: the loop over the levels (read it first)
``level``           :class:`Level` (the interface of a level kind), the state it changes
``levels``          the level kinds and their registry ``LEVELS``
``articulation``    level ``articulated``: :class:`Articulation` and its numba kernel
``proportions``     level ``proportions``: :class:`Proportions`
``start``           the start: similarity alignment and/or the joint search
``align``           the whole-skeleton similarity alignment (inertia axes + ICP)
``pose_search``     the sampled joint search (start and ``search`` levels)
``target``          the target surface checked and cleaned, the bone scale
``config``          defaults, presets, one validator for every key
``result``          :class:`RegistrationResult`
=================== =================================================================
"""

from .articulation import Articulation
from .config import config_hash, default_config_path, load_config, presets
from .driver import register
from .proportions import Proportions
from .result import RegistrationResult
from .target import bone_scale, prepare_target

__all__ = [
    "Articulation",
    "Proportions",
    "RegistrationResult",
    "bone_scale",
    "config_hash",
    "default_config_path",
    "load_config",
    "prepare_target",
    "presets",
    "register",
]
