"""Dataset statistics kept inside the policy, so guidance can move between normalised and physical units.

The pre/post-processors own normalisation for the model's inputs and outputs; value guidance, the
guardrail, PrefMem snippets and the force head need the same maps *inside* the sampler (differentiably,
for gradients in physical units). The statistics are stored as buffers (so they travel in
`model.safetensors`) and applied with LeRobot's own `NormalizerProcessorStep` transform.
"""

import torch
from torch import Tensor, nn

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.processor import NormalizerProcessorStep

STAT_NAMES = ("min", "max", "mean", "std")


def _buffer_name(key: str, stat: str) -> str:
    return f"{key.replace('.', '__')}__{stat}"


class PolicyStatistics(nn.Module):
    """Per-feature statistics as buffers (NaN until set), with LeRobot's (un)normalisation."""

    def __init__(self, features: dict[str, PolicyFeature], norm_map: dict, dataset_stats: dict | None = None):
        super().__init__()
        self.features = dict(features)
        self.norm_map = norm_map
        for key, ft in self.features.items():
            # Image statistics are per channel, (C, 1, 1), as LeRobot stores them.
            shape = (ft.shape[0], 1, 1) if ft.type is FeatureType.VISUAL else tuple(ft.shape)
            for stat in STAT_NAMES:
                value = torch.full(shape, float("nan"))
                if dataset_stats and key in dataset_stats and stat in dataset_stats[key]:
                    value = torch.as_tensor(dataset_stats[key][stat], dtype=torch.float32).reshape(shape)
                self.register_buffer(_buffer_name(key, stat), value)
        self._step: NormalizerProcessorStep | None = None
        self._step_device = None
        self._affine: dict = {}

    def has(self, key: str) -> bool:
        if key not in self.features:
            return False
        mode = self.norm_map.get(self.features[key].type)
        needed = ("mean", "std") if mode is not None and mode.value == "MEAN_STD" else ("min", "max")
        return all(torch.isfinite(getattr(self, _buffer_name(key, s))).all() for s in needed)

    def stat(self, key: str, name: str) -> Tensor:
        """The dataset statistic `name` (one of STAT_NAMES) of feature `key`; NaN where none was given."""
        if key not in self.features or name not in STAT_NAMES:
            raise KeyError(f"No {name!r} statistic of {key!r} (features: {', '.join(self.features)}).")
        return getattr(self, _buffer_name(key, name))

    def _normalizer(self, device) -> NormalizerProcessorStep:
        if self._step is None or self._step_device != device:
            stats = {
                key: {s: getattr(self, _buffer_name(key, s)).squeeze() if self.features[key].type is
                      FeatureType.VISUAL else getattr(self, _buffer_name(key, s)) for s in STAT_NAMES}
                for key in self.features if self.has(key)
            }
            self._step = NormalizerProcessorStep(features=self.features, norm_map=self.norm_map, stats=stats,
                                                 device=device)
            self._step_device = device
        return self._step

    def _apply(self, fn, *args, **kwargs):  # buffers moved or reloaded: rebuild the cached maps
        self._step, self._affine = None, {}
        return super()._apply(fn, *args, **kwargs)

    def _load_from_state_dict(self, *args, **kwargs):
        self._step, self._affine = None, {}
        return super()._load_from_state_dict(*args, **kwargs)

    def _transform(self, x: Tensor, key: str, inverse: bool) -> Tensor:
        # Every LeRobot normalisation mode is affine, so the transform is read off LeRobot's own
        # implementation once (at 0 and 1) and then applied as x * scale + offset: the same map, without
        # the per-call bookkeeping, which matters inside the sampler's loop.
        cache_key = (key, inverse, x.device, x.dtype)
        affine = self._affine.get(cache_key)
        if affine is None:
            if not self.has(key):
                raise RuntimeError(
                    f"The policy has no dataset statistics for `{key}`: train it with lerobot-train (which "
                    "passes the dataset's stats) or load a checkpoint that has them."
                )
            # Plain tensors even when first called under inference_mode, so that guidance can
            # differentiate through the map later.
            with torch.inference_mode(False), torch.no_grad():
                step = self._normalizer(x.device)
                ftype = self.features[key].type
                ref = self._reference(key)
                # float64: on a dimension that is constant in the data LeRobot divides by its eps (1e-8),
                # and x * 2e8 + offset cancels to garbage in float32 (0 where LeRobot gives -1).
                zero = torch.zeros(ref.shape, device=x.device, dtype=torch.float64)
                offset = step._apply_transform(zero, key, ftype, inverse=inverse)
                scale = step._apply_transform(zero + 1, key, ftype, inverse=inverse) - offset
                if not inverse:
                    # Such a dimension maps to LeRobot's value at the constant, whatever x is: the
                    # data never varied there, and LeRobot's own slope (1/eps) is no usable map.
                    constant = scale.abs() > 1e6
                    at_ref = step._apply_transform(ref.to(device=x.device, dtype=torch.float64), key, ftype,
                                                   inverse=False)
                    offset = torch.where(constant, at_ref, offset)
                    scale = torch.where(constant, torch.zeros_like(scale), scale)
                scale, offset = scale.to(x.dtype), offset.to(x.dtype)
            affine = self._affine[cache_key] = (scale, offset)
        scale, offset = affine
        return x * scale + offset

    def _reference(self, key: str) -> Tensor:
        """The value a constant dimension of `key` holds in the data: its mean (MEAN_STD) or min."""
        mode = self.norm_map.get(self.features[key].type)
        stat = "mean" if mode is not None and mode.value == "MEAN_STD" else "min"
        return getattr(self, _buffer_name(key, stat))

    def normalize(self, x: Tensor, key: str) -> Tensor:
        return self._transform(x, key, inverse=False)

    def unnormalize(self, x: Tensor, key: str) -> Tensor:
        return self._transform(x, key, inverse=True)
