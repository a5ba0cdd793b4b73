import pytest

from lerobot_policy_cfvla._compat import REQUIRED_LEROBOT_API, check_lerobot_api


def test_installed_lerobot_has_every_api_the_plugin_uses():
    check_lerobot_api()
    assert len(REQUIRED_LEROBOT_API) >= 5


def test_missing_api_names_itself_and_the_supported_release():
    with pytest.raises(
        ImportError, match=r"lerobot\.policies\.common\.flow_matching\.removed_helper.*==0\.6\.1"
    ):
        check_lerobot_api((("lerobot.policies.common.flow_matching", "removed_helper"),))
    with pytest.raises(ImportError, match=r"no lerobot\.nonexistent_module\.x"):
        check_lerobot_api((("lerobot.nonexistent_module", "x"),))


def test_with_an_unsupported_lerobot_choosing_the_policy_type_names_the_reason():
    """LeRobot's plugin loader only logs the import error: --policy.type=cfvla must still say what is wrong."""
    import subprocess
    import sys

    script = """
import draccus, logging
import lerobot.policies.common.flow_matching as fm
del fm.euler_integrate  # an older LeRobot without this helper
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.configs.policies import PreTrainedConfig
from dataclasses import dataclass
@dataclass
class Run:
    policy: PreTrainedConfig
register_third_party_plugins()
try:
    draccus.parse(Run, args=["--policy.type=cfvla", "--policy.device=cpu"])
except BaseException as e:
    chain = []
    while e is not None:
        chain.append(str(e)); e = e.__cause__ or e.__context__
    print("RAISED:", " | ".join(chain))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert "RAISED:" in out.stdout, out.stderr[-2000:]
    assert "--policy.type=cfvla is unavailable" in out.stdout
    assert "flow_matching.euler_integrate" in out.stdout and "==0.6.1" in out.stdout
    assert "lerobot_policy_cfvla could not load" in out.stderr  # and the log line is at ERROR level
