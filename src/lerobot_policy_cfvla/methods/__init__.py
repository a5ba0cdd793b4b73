"""Backbone-agnostic objectives and samplers (CF, flow matching, MIP)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .base import LossOutput, Method, Prediction, Predictor
from .cf import CFMethod, CFSettings
from .flow import FlowMethod, FlowSettings
from .mip import MIPMethod, MIPSettings

if TYPE_CHECKING:
    from ..configuration_cfvla import CFVLAConfig

__all__ = [
    "CFMethod",
    "CFSettings",
    "FlowMethod",
    "FlowSettings",
    "LossOutput",
    "MIPMethod",
    "MIPSettings",
    "Method",
    "Prediction",
    "Predictor",
    "make_method",
]


def make_method(config: CFVLAConfig) -> Method:
    """Build the method named by ``config.method`` from the config's fields."""
    if config.method == "cf":
        return CFMethod(
            CFSettings(
                fine_time=config.fine_time,
                fine_step_size=float(config.fine_step_size),
                noise_variance=config.noise_variance,
                kl_weight=config.kl_weight,
                proxy_weight=config.proxy_weight,
                phase1_log_var_weight=config.phase1_log_var_weight,
                coarse_input=config.coarse_input,
                coarse_inference=config.coarse_inference,
                variance_modeling=config.variance_modeling,
                detach_coarse_sample=config.detach_coarse_sample,
                refinement=config.refinement,
                log_var_min=config.log_var_min,
                log_var_max=config.log_var_max,
            )
        )
    if config.method == "flow":
        return FlowMethod(
            FlowSettings(
                num_inference_steps=config.num_inference_steps,
                time_beta_alpha=config.flow_time_beta_alpha,
                time_beta_beta=config.flow_time_beta_beta,
            )
        )
    if config.method == "mip":
        return MIPMethod(MIPSettings(fine_time=config.mip_fine_time))
    raise ValueError(f"Unknown method {config.method!r}; choose cf, flow or mip.")
