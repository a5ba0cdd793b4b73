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
