"""LeRobot's own pi0.5 modules at the plugin's tiny sizes (for tests and the tiny runs of the pi05 benchmarks)."""

from __future__ import annotations

from contextlib import ExitStack
from unittest import mock


def lerobot_pi05_at_tiny_sizes():
    """Patch LeRobot's pi05 modules so that ``PI05Policy`` builds at ``TINY_SIZES``.

    LeRobot 0.6.1 knows only the full Gemma variants and a full-size SigLIP; the patch swaps in the plugin's
    size-configurable ``PaliGemmaWithExpertModel`` subclass, so LeRobot's own ``PI05Pytorch`` / ``PI05Policy``
    code (prefix/suffix embedding, denoise step, sampler, loss, loading) runs unchanged on a tiny network.
    """
    from lerobot.policies.pi05 import modeling_pi05

    from lerobot_policy_cfvla.backbones.pi05_network import TINY_SIZES, SizedPaliGemmaWithExpert

    def sized(vlm, expert, use_adarms=None, precision="float32", image_size=224, **flags):
        return SizedPaliGemmaWithExpert(TINY_SIZES, precision, **flags)

    def gemma(variant: str):
        return TINY_SIZES.gemma("vlm" if variant == "gemma_2b" else "expert")

    stack = ExitStack()
    stack.enter_context(mock.patch.object(modeling_pi05, "get_gemma_config", gemma))
    stack.enter_context(mock.patch.object(modeling_pi05, "PaliGemmaWithExpertModel", sized))
    return stack
