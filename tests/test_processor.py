"""The policy's processors: `observation.preference` (the user's statement, decoded by the guidance
layer in the env's units) stays un-normalised when built from dataset statistics, when fine-tuned
(`lerobot-train --policy.path` hands the normaliser every key's statistics) and when loaded from a
checkpoint that saved them."""

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import make_default_pre_post_processors

from lerobot_ragdiff.processor_ragdiff import make_ragdiff_pre_post_processors
from test_policy import make_config

STATE, PREF, ACT = "observation.state", "observation.preference", "action"


def stats_of(config) -> dict:
    features = {**config.input_features, **config.output_features}
    return {k: {"min": torch.zeros(f.shape), "max": torch.full(f.shape, 10.0), "mean": torch.full(f.shape, 5.0),
                "std": torch.full(f.shape, 2.0)} for k, f in features.items()}


def through(pre, preference: torch.Tensor) -> dict:
    return pre({STATE: torch.full((1, 2), 10.0), PREF: preference.clone()})


def test_the_preference_stays_raw_built_fine_tuned_and_loaded(tmp_path):
    config = make_config(input_features={STATE: PolicyFeature(FeatureType.STATE, (2,)),
                                         PREF: PolicyFeature(FeatureType.STATE, (4,))},
                         output_features={ACT: PolicyFeature(FeatureType.ACTION, (2,))})
    stats = stats_of(config)
    preference = torch.tensor([[7115.9, 412.4, 195.2, 1.0]])
    built, post = make_ragdiff_pre_post_processors(config, dataset_stats=stats)
    out = through(built, preference)
    torch.testing.assert_close(out[PREF], preference)
    torch.testing.assert_close(out[STATE], torch.ones(1, 2))  # MIN_MAX to [-1, 1]: the rest is normalised
    built.save_pretrained(tmp_path / "good")
    post.save_pretrained(tmp_path / "good")
    # Fine-tuning: lerobot-train loads the checkpoint's processors with the dataset's statistics of every key.
    overrides = {"normalizer_processor": {"stats": stats, "features": {**config.input_features, **config.output_features},
                                          "norm_map": config.normalization_mapping}}
    tuned, _ = make_pre_post_processors(config, pretrained_path=tmp_path / "good", preprocessor_overrides=overrides)
    torch.testing.assert_close(through(tuned, preference)[PREF], preference)
    torch.testing.assert_close(through(tuned, preference)[STATE], torch.ones(1, 2))
    # A checkpoint fine-tuned before that was handled saved the preference's statistics: loading drops them.
    saved, saved_post = make_default_pre_post_processors(config, stats)
    assert PREF in next(s for s in saved.steps if hasattr(s, "stats")).stats
    saved.save_pretrained(tmp_path / "old")
    saved_post.save_pretrained(tmp_path / "old")
    loaded, _ = make_pre_post_processors(config, pretrained_path=tmp_path / "old")
    torch.testing.assert_close(through(loaded, preference)[PREF], preference)
    torch.testing.assert_close(through(loaded, preference)[STATE], torch.ones(1, 2))
