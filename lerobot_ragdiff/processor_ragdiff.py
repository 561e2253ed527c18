"""Pre/post-processors of the RAG-Diff policy: LeRobot's default steps (rename, batch, device,
normalise inputs and targets; un-normalise actions), as for LeRobot's diffusion policy.

`observation.preference` is left un-normalised: it is the user's explicit statement, decoded by the
guidance layer in the env's documented units, never an input of the denoiser."""

from typing import Any

import torch

from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors
from lerobot.processor.factory import load_pretrained_policy_processors
from lerobot.processor.normalize_processor import NormalizerProcessorStep, hotswap_stats

from .configuration_ragdiff import RagDiffConfig

RAW_KEYS = ("observation.preference",)


def make_ragdiff_pre_post_processors(
    config: RagDiffConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    if dataset_stats is not None:
        dataset_stats = _without_raw_keys(dataset_stats)
    return make_default_pre_post_processors(config, dataset_stats)


def _without_raw_keys(stats: dict) -> dict:
    return {k: v for k, v in stats.items() if k not in RAW_KEYS}


def make_ragdiff_pre_post_processors_from_pretrained(
    config: RagDiffConfig,
    pretrained_path,
    *,
    revision: str | None = None,
    dataset_stats=None,
    dataset_meta=None,
    preprocessor_overrides: dict[str, Any] | None = None,
    postprocessor_overrides: dict[str, Any] | None = None,
    preprocessor_config_filename: str = "policy_preprocessor.json",
    postprocessor_config_filename: str = "policy_postprocessor.json",
):
    """A checkpoint's saved processors (LeRobot's hook for loading them), `observation.preference` left
    un-normalised as in a new one. `lerobot-train --policy.path` (fine-tuning) hands the normaliser the
    dataset's statistics of every key, and a checkpoint fine-tuned without this hook saved them: its
    preference vectors would be normalised and no statement decoded."""
    if preprocessor_overrides and "stats" in preprocessor_overrides.get("normalizer_processor", {}):
        normalizer = dict(preprocessor_overrides["normalizer_processor"])
        normalizer["stats"] = _without_raw_keys(normalizer["stats"] or {})
        preprocessor_overrides = dict(preprocessor_overrides, normalizer_processor=normalizer)
    pre, post = load_pretrained_policy_processors(
        pretrained_path, revision=revision, preprocessor_overrides=preprocessor_overrides,
        postprocessor_overrides=postprocessor_overrides, preprocessor_config_filename=preprocessor_config_filename,
        postprocessor_config_filename=postprocessor_config_filename, trust_remote_code=config.trust_remote_code)
    for step in pre.steps:
        if isinstance(step, NormalizerProcessorStep) and any(k in (step.stats or {}) for k in RAW_KEYS):
            pre = hotswap_stats(pre, _without_raw_keys(step.stats))
            break
    return pre, post
