"""Fail early, with the fix in the message, when the installed LeRobot lacks an internal API the plugin uses."""

from __future__ import annotations

import importlib

SUPPORTED_LEROBOT = "0.6.1"

# (module, attribute) pairs the plugin imports from LeRobot; these moved between 0.6.0 and 0.6.1.
REQUIRED_LEROBOT_API = (
    ("lerobot.configs.policies", "PreTrainedConfig"),
    ("lerobot.policies.pretrained", "PreTrainedPolicy"),
    ("lerobot.policies.common.flow_matching", "euler_integrate"),
    ("lerobot.policies.common.flow_matching", "sample_time_beta"),
    ("lerobot.processor.factory", "make_default_policy_processor_steps"),
    ("lerobot.processor.factory", "make_policy_processor_pipelines"),
    ("lerobot.processor", "ObservationProcessorStep"),
    ("lerobot.processor", "ProcessorStepRegistry"),
    ("lerobot.optim.schedulers", "CosineDecayWithWarmupSchedulerConfig"),
)


def check_lerobot_api(required: tuple[tuple[str, str], ...] = REQUIRED_LEROBOT_API) -> None:
    """Raise ImportError naming the missing LeRobot API, the installed version and the supported one."""
    try:
        import lerobot

        installed = getattr(lerobot, "__version__", "unknown")
    except ImportError as e:
        raise ImportError(
            f"lerobot_policy_cfvla needs LeRobot: pip install 'lerobot[dataset,training]=={SUPPORTED_LEROBOT}'."
        ) from e
    for module_name, attribute in required:
        try:
            found = hasattr(importlib.import_module(module_name), attribute)
        except ImportError:
            found = False
        if not found:
            raise ImportError(
                f"lerobot_policy_cfvla supports LeRobot {SUPPORTED_LEROBOT}, but the installed LeRobot "
                f"({installed}) has no {module_name}.{attribute}. Install the supported release: "
                f"pip install 'lerobot[dataset,training]=={SUPPORTED_LEROBOT}'."
            )


def register_unavailable_policy(reason: ImportError, name: str = "cfvla") -> None:
    """Register ``--policy.type=<name>`` as a config that raises ``reason``, when the plugin cannot load.

    LeRobot's plugin discovery logs a plugin's import error and goes on, so the user would only see draccus'
    "invalid choice cfvla" at the end of a long usage message. With this stand-in registered, choosing the
    type raises the real reason (unsupported LeRobot, with the pip command) instead.
    """
    import logging
    from dataclasses import dataclass

    try:
        from lerobot.configs.policies import PreTrainedConfig
    except ImportError:  # no LeRobot config registry at all: nothing to register with
        return
    logging.getLogger(__name__).error(f"lerobot_policy_cfvla could not load: {reason}")
    message = str(reason)

    @dataclass
    class UnavailableCFVLAConfig(PreTrainedConfig):
        """Stand-in for CFVLAConfig when the plugin cannot load (see ``register_unavailable_policy``)."""

        def __new__(cls, *args: object, **kwargs: object) -> UnavailableCFVLAConfig:
            raise ImportError(f"--policy.type={name} is unavailable: {message}")

    try:
        PreTrainedConfig.register_subclass(name)(UnavailableCFVLAConfig)
    except Exception:  # a registry of another shape: the logged error is all we can give
        return
