"""PolicyStatistics applies LeRobot's normalisation inside the policy: it must agree with the
pre-processor's NormalizerProcessorStep on every dimension, the ones constant in the data included
(their stats divide by LeRobot's eps, where a float32 affine map cancels to garbage)."""

import pytest
import torch

from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.processor import NormalizerProcessorStep

from lerobot_ragdiff.normalization import PolicyStatistics

# A shelf's height (0.4, constant in every episode), a gripper flag that is always 1, and two
# dimensions that vary: the layout of ShelfCleaning's and MedicineHandover's observations.
DATA = torch.tensor([[0.4, 1.0, -0.3, 2.0], [0.4, 1.0, 0.5, 7.5], [0.4, 1.0, 0.1, 3.0]])
CONSTANT = torch.tensor([True, True, False, False])


@pytest.mark.parametrize("mode", [NormalizationMode.MIN_MAX, NormalizationMode.MEAN_STD])
def test_normalisation_matches_the_preprocessor_on_constant_dims_too(mode):
    features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(4,))}
    stats = {"observation.state": {"min": DATA.min(0).values, "max": DATA.max(0).values,
                                   "mean": DATA.mean(0), "std": DATA.std(0, unbiased=False)}}
    norm_map = {FeatureType.STATE: mode}
    ours = PolicyStatistics(features, norm_map, stats)
    lerobot = NormalizerProcessorStep(features=features, norm_map=norm_map, stats=stats)

    expected = lerobot._apply_transform(DATA.clone(), "observation.state", FeatureType.STATE)
    got = ours.normalize(DATA, "observation.state")
    assert torch.allclose(got, expected, atol=1e-5), (got, expected)
    # The constant dims hold LeRobot's value at the constant (-1 for MIN_MAX, 0 for MEAN_STD) ...
    assert torch.allclose(got[:, CONSTANT], torch.full_like(got[:, CONSTANT], -1.0 if mode is
                                                           NormalizationMode.MIN_MAX else 0.0))
    # ... and unnormalise back to it, as the varying dims round-trip.
    back = ours.unnormalize(got, "observation.state")
    assert torch.allclose(back, DATA, atol=1e-5)
