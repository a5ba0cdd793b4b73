r"""``cfvla-policy-server``: LeRobot's async-inference policy server, unchanged, serving cfvla checkpoints.

LeRobot 0.6.1's ``lerobot.async_inference.policy_server`` refuses any policy type outside its hard-coded
``SUPPORTED_POLICIES`` list and never imports plugins, so ``python -m lerobot.async_inference.policy_server``
cannot serve cfvla. This entry point imports the plugin (which registers the ``cfvla`` policy type with LeRobot's
factory), adds ``cfvla`` to that list, and runs LeRobot's own ``serve`` with the same command-line options::

    cfvla-policy-server --host=0.0.0.0 --port=8080 --fps=30 --inference_latency=0.033 --obs_queue_timeout=2

Robots connect with LeRobot's own client, naming the policy type and a cfvla checkpoint::

    python -m lerobot.async_inference.robot_client --server_address=<host>:8080 --policy_type=cfvla \\
        --pretrained_name_or_path=<checkpoint or hub id> --policy_device=cuda --actions_per_chunk=50 ...

Everything else (the gRPC protocol, observation handling, the saved processors, action timing) is LeRobot's.
"""

from __future__ import annotations

from typing import Any

POLICY_TYPE = "cfvla"
INSTALL_HINT = (
    "pip install 'lerobot[async]==0.6.1' (or the plugin's extra: pip install 'lerobot_policy_cfvla[async]')"
)


def _server_module() -> Any:
    """LeRobot's policy-server module, or an ImportError that names the extra to install."""
    try:
        import lerobot.async_inference.policy_server as server
    except ImportError as err:
        raise ImportError(f"LeRobot's async inference needs gRPC ({err}): {INSTALL_HINT}") from err
    return server


def register_cfvla() -> list[str]:
    """Import the plugin and add ``cfvla`` to LeRobot's supported server policies; return that list."""
    import lerobot_policy_cfvla  # noqa: F401 (registers the cfvla config and policy classes)

    server = _server_module()
    from lerobot.async_inference import constants

    for supported in (constants.SUPPORTED_POLICIES, server.SUPPORTED_POLICIES):
        if POLICY_TYPE not in supported:
            supported.append(POLICY_TYPE)
    return server.SUPPORTED_POLICIES


def main() -> None:
    """Run LeRobot's ``serve`` (command-line options as ``lerobot.async_inference.policy_server``)."""
    register_cfvla()
    _server_module().serve()


if __name__ == "__main__":
    main()
