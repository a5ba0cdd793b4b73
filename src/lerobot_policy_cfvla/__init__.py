"""CF-VLA for LeRobot: coarse-to-fine two-step action generation (``--policy.type=cfvla``).

Importing the package registers the ``cfvla`` config type, the custom processor steps and the
``metaworld_fast`` (``envs.py``), ``cfvla_bypass`` (``bypass.py``) and ``cfvla_gates`` (``gates.py``) env types
and the simulated
``cfvla_bypass_robot`` robot type (``sim_robot.py``), which is what LeRobot's plugin discovery (any
installed ``lerobot_policy_*`` distribution) relies on.
"""

from importlib.metadata import PackageNotFoundError, version

from ._compat import check_lerobot_api, register_unavailable_policy

try:
    check_lerobot_api()
except ImportError as unsupported:
    register_unavailable_policy(unsupported)  # so that --policy.type=cfvla names the reason
    raise

from . import bypass, envs, gates  # noqa: F401 (register --env.type=cfvla_bypass, cfvla_gates, metaworld_fast)
from .configuration_cfvla import CFVLAConfig
from .libero_assets import wire_libero_assets
from .modeling_cfvla import CFVLAPolicy
from .processor_cfvla import (
    ByteTaskTokenizerStep,
    FillMissingTaskStep,
    make_cfvla_pre_post_processors,
)
from .sim_robot import CFVLABypassRobot, CFVLABypassRobotConfig  # --robot.type=cfvla_bypass_robot

wire_libero_assets()  # LeRobot's LIBERO offline with the [libero] extra's asset packages (no-op without LIBERO)

try:
    __version__ = version("lerobot_policy_cfvla")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"

__all__ = [
    "ByteTaskTokenizerStep",
    "CFVLABypassRobot",
    "CFVLABypassRobotConfig",
    "CFVLAConfig",
    "CFVLAPolicy",
    "FillMissingTaskStep",
    "make_cfvla_pre_post_processors",
]
