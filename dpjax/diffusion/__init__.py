"""Diffusion process: noise schedules, forward noising and samplers; `flow`: flow matching."""

from dpjax.diffusion.samplers import (
    METHODS,
    TIMESTEP_SPACINGS,
    check_timestep_spacing,
    ddim_step,
    ddpm_step,
    inference_timesteps,
    sample,
    timestep_pairs,
)
from dpjax.diffusion.schedules import (
    PREDICTION_TYPES,
    SCHEDULE_NAMES,
    NoiseSchedule,
    add_noise,
    alpha_cumprod_at,
    log_alpha_cumprod_at,
    make_betas,
    make_schedule,
    predict_x0_and_eps,
    training_target,
)

from dpjax.diffusion import flow

__all__ = [
    "METHODS",
    "PREDICTION_TYPES",
    "SCHEDULE_NAMES",
    "TIMESTEP_SPACINGS",
    "NoiseSchedule",
    "add_noise",
    "flow",
    "alpha_cumprod_at",
    "check_timestep_spacing",
    "log_alpha_cumprod_at",
    "ddim_step",
    "ddpm_step",
    "inference_timesteps",
    "make_betas",
    "make_schedule",
    "predict_x0_and_eps",
    "sample",
    "timestep_pairs",
    "training_target",
]
