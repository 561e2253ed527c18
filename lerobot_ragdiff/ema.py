"""Exponential moving average of the base's weights, which Chi et al.'s Diffusion Policy samples with."""

import copy

import torch
from torch import Tensor, nn
from torch.optim.swa_utils import AveragedModel


def ema_decay(n_averaged: int, power: float, max_decay: float) -> float:
    """Decay of the update after `n_averaged` earlier ones: diffusers' `EMAModel` warm-up with
    inv_gamma 1, 1 - (1 + n)^-power capped at `max_decay` (the first update copies the weights)."""
    return min(1.0 - (1.0 + n_averaged) ** -power, max_decay)


class WeightAverage(AveragedModel):
    """A frozen copy of a module whose weights follow the trained ones by `ema_decay`.

    torch's `AveragedModel` keeps the copy (`.module`) and the update count (`n_averaged`, a buffer) in
    the state dict, so checkpoints and `--resume` carry the average with the weights. `shared` objects
    (the policy's config) are referenced by the copy, not copied: a run-time override of the config
    (a sampler mode, a guidance scale) must reach the averaged model that samples.
    """

    def __init__(self, model: nn.Module, power: float, max_decay: float, shared: tuple = ()):
        def lerp_all(averaged: list[Tensor], current: list[Tensor], n_averaged: Tensor) -> None:
            decay = ema_decay(int(n_averaged), power, max_decay)
            torch._foreach_lerp_(averaged, current, 1.0 - decay)

        super().__init__(model, multi_avg_fn=lerp_all)
        self.module = copy.deepcopy(model, memo={id(obj): obj for obj in shared}).requires_grad_(False)
