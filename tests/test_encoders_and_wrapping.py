"""Retrieval encoders through transformers (tiny models built from configs, loaded back with
`from_pretrained`), language retrieval, Hub-layout memory loading, and wrapping a LeRobot `diffusion`
checkpoint as the frozen base."""

import shutil

import numpy as np
import pytest
import torch

from lerobot_ragdiff.memory.encoders import HFImageTextEncoder, HFTextEncoder
from lerobot_ragdiff.memory.store import PrefMem

WORDS = ["bring", "me", "the", "orange", "juice", "box", "soda", "can", "please", "a", "."]


def write_tokenizer(folder):
    from transformers import BertTokenizerFast

    vocab = folder / "vocab.txt"
    vocab.write_text("\n".join(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", *WORDS]) + "\n")
    BertTokenizerFast(vocab_file=str(vocab), model_max_length=16).save_pretrained(folder)
    return 5 + len(WORDS)


@pytest.fixture(scope="module")
def tiny_image_text_models(tmp_path_factory):
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel, SiglipConfig, SiglipImageProcessor, SiglipModel

    paths = {}
    torch.manual_seed(0)
    for kind in ("clip", "siglip"):
        folder = tmp_path_factory.mktemp(kind)
        vocab_size = write_tokenizer(folder)
        text = dict(vocab_size=vocab_size, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                    num_attention_heads=2, max_position_embeddings=16)
        vision = dict(image_size=32, patch_size=8, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                      num_attention_heads=2)
        if kind == "clip":
            CLIPModel(CLIPConfig(text_config=text, vision_config=vision, projection_dim=16)).save_pretrained(folder)
            CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32}).save_pretrained(folder)
        else:
            SiglipModel(SiglipConfig(text_config=text, vision_config=vision)).save_pretrained(folder)
            SiglipImageProcessor(size={"height": 32, "width": 32}).save_pretrained(folder)
        paths[kind] = str(folder)
    return paths


@pytest.mark.parametrize("kind", ["clip", "siglip"])
def test_image_text_encoder_keys_are_normalised_window_averages(tiny_image_text_models, kind):
    encoder = HFImageTextEncoder(kind, tiny_image_text_models[kind])
    frames = torch.randint(0, 255, (3, 2, 3, 48, 48), dtype=torch.uint8)
    keys = encoder.encode_windows({"observation.image": frames})
    assert keys.shape[0] == 3
    np.testing.assert_allclose(np.linalg.norm(keys, axis=1), 1.0, rtol=1e-5)
    # The key is the average of the per-frame latents: a window of one repeated frame equals that frame's.
    same = encoder.encode_windows({"observation.image": frames[:, :1].repeat(1, 2, 1, 1, 1)})
    single = encoder.encode_images(frames[:, 0])
    single /= np.linalg.norm(single, axis=1, keepdims=True)
    np.testing.assert_allclose(same, single, rtol=1e-4, atol=1e-5)
    texts = encoder.encode_texts(["bring me the orange juice box", "a soda can"])
    assert texts.shape == (2, keys.shape[1])  # one space: language retrieves image entries
    with pytest.raises(ValueError, match="camera frames"):
        encoder.encode_windows({"observation.state": torch.zeros(1, 2, 2)})


def test_language_query_retrieves_the_entries_of_that_instruction(tmp_path):
    from transformers import BertConfig, BertModel

    vocab_size = write_tokenizer(tmp_path)
    BertModel(BertConfig(vocab_size=vocab_size, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                         intermediate_size=64, max_position_embeddings=16)).save_pretrained(tmp_path)
    text = HFTextEncoder(str(tmp_path))
    instructions = ["bring me the orange juice box", "bring me the soda can"] * 5
    rng = np.random.default_rng(0)
    keys = rng.normal(size=(10, 8)).astype(np.float32)
    keys /= np.linalg.norm(keys, axis=1, keepdims=True)
    entries = [{"instruction": t, "preference": {"goal": [float(i % 2), 0.0, 0.5]}} for i, t in enumerate(instructions)]
    memory = PrefMem(keys, {"action": np.zeros((10, 4, 3), np.float32)}, entries, {"encoder": "policy"},
                     text_embeddings=text.encode_texts(instructions))
    result = memory.query_text(text.encode_texts(["bring me the soda can"]), top_n=3)
    assert all(instructions[i] == "bring me the soda can" for i in result.indices[0])
    assert memory.preferences[result.indices[0, 0]].goal == (1.0, 0.0, 0.5)
    # Re-attaching a memory (the benchmark does it every episode) keeps the loaded text model.
    from types import SimpleNamespace

    from lerobot_ragdiff.memory.encoders import make_text_encoder

    cfg = SimpleNamespace(text_encoder=str(tmp_path))
    assert make_text_encoder(cfg, None, previous=text) is text
    other = tmp_path / "other"
    BertModel(BertConfig(vocab_size=vocab_size, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                         intermediate_size=64, max_position_embeddings=16)).save_pretrained(other)
    write_tokenizer(other)
    assert make_text_encoder(SimpleNamespace(text_encoder=str(other)), None, previous=text).fingerprint == str(other)


def test_memory_loads_from_a_hub_style_snapshot_folder(tmp_path):
    """A dataset repo snapshot is the memory folder itself: same layout, loaded by the same loader."""
    from test_memory import random_memory

    memory = random_memory(root=tmp_path / "local")
    memory.save()
    snapshot = tmp_path / "hub_cache" / "datasets--user--prefmem" / "snapshots" / "abc123"
    shutil.copytree(tmp_path / "local", snapshot, ignore=shutil.ignore_patterns(".*"))
    loaded = PrefMem.from_pretrained(str(snapshot))
    assert len(loaded) == len(memory) and loaded.manifest["checksum"] == memory.manifest["checksum"]


# --- wrapping a LeRobot diffusion checkpoint ----------------------------------------------------------

@pytest.fixture(scope="module")
def diffusion_checkpoint(tmp_path_factory):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (2,)),
              "observation.environment_state": PolicyFeature(FeatureType.ENV, (4,))}
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
    cfg = DiffusionConfig(device="cpu", input_features=inputs, output_features=outputs, horizon=8, n_action_steps=4,
                          down_dims=(16, 32), num_inference_steps=5, pretrained_backbone_weights=None)
    stats = {k: {"min": torch.zeros(f.shape), "max": torch.full(f.shape, 100.0), "mean": torch.full(f.shape, 50.0),
                 "std": torch.full(f.shape, 10.0)} for k, f in {**inputs, **outputs}.items()}
    folder = tmp_path_factory.mktemp("diffusion_ckpt")
    DiffusionPolicy(cfg).save_pretrained(folder)
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    return folder


def test_wrapped_diffusion_base_supports_dp_sr_value_and_refuses_iatten(diffusion_checkpoint):
    from lerobot_ragdiff.configuration_ragdiff import GuidanceConfig, RagDiffConfig
    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    region = {"regions": [{"kind": "circle", "center": [50.0, 50.0], "radius": 30.0}]}
    config = RagDiffConfig(device="cpu", base_policy_path=str(diffusion_checkpoint), pretrained_backbone_weights=None,
                           guidance=GuidanceConfig(preference=region, value_scale=2.0, value_schedule="constant"))
    policy = RagDiffPolicy(config).eval()
    assert config.horizon == 8 and config.n_action_steps == 4  # taken from the wrapped checkpoint
    assert torch.isfinite(policy.stats.unnormalize(torch.zeros(2), "action")).all()
    obs = {"observation.state": torch.zeros(2, 2), "observation.environment_state": torch.zeros(2, 4)}
    chunks = {}
    for mode in ("dp", "sr", "value", "ragdiff_guard"):
        policy.config.sampler = mode
        policy.reset()
        if mode == "ragdiff_guard":
            with pytest.raises(ValueError, match="I-Atten"):
                policy.select_action(obs)
            continue
        torch.manual_seed(0)
        with torch.inference_mode():
            assert policy.select_action(obs).shape == (2, 2)
        chunks[mode] = policy.stats.unnormalize(policy.last_chunk, "action")
    inside = {m: ((c - 50.0).norm(dim=-1) < 30.0).float().mean().item() for m, c in chunks.items()}
    assert inside["value"] <= inside["dp"]
    policy.config.sampler = "iatten"
    with pytest.raises(ValueError, match="I-Atten"):
        policy.reset() or policy.select_action(obs)


def test_encoder_load_names_real_key_problems_only(tmp_path, caplog, capsys):
    """A stale `position_ids` buffer (older checkpoints, the MiniLM wheel) loads quietly; a weight the model
    does not have is named in one warning."""
    from safetensors.torch import load_file, save_file
    from transformers import BertConfig, BertModel

    from lerobot_ragdiff.memory.encoders import load_pretrained_encoder

    BertModel(BertConfig(vocab_size=40, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                         intermediate_size=64, max_position_embeddings=16)).save_pretrained(tmp_path)
    weights = load_file(tmp_path / "model.safetensors")
    weights["embeddings.position_ids"] = torch.arange(16).unsqueeze(0)
    save_file(weights, tmp_path / "model.safetensors", metadata={"format": "pt"})
    with caplog.at_level("WARNING"):
        model = load_pretrained_encoder(str(tmp_path))
    assert not model.training
    assert "LOAD REPORT" not in capsys.readouterr().err and not caplog.records

    weights["pooler.extra.weight"] = torch.zeros(3)
    save_file(weights, tmp_path / "model.safetensors", metadata={"format": "pt"})
    with caplog.at_level("WARNING"):
        load_pretrained_encoder(str(tmp_path))
    assert [r.getMessage() for r in caplog.records] == [
        f"Loading {tmp_path}: unexpected keys ['pooler.extra.weight']"]
