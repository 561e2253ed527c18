"""The networks of the RAG-Diff policy: observation tokenizer, attention blocks, denoiser, `RagDiffModel`.

The denoiser follows Chi et al.'s transformer variant of Diffusion Policy with one change the method
needs: the diffusion-step embedding is added to the action tokens instead of being a memory token, so
the cross-attention memory (context tokens C, optionally with retrieved prompt tokens P) does not depend
on the denoising step and its keys/values are computed once per action chunk (`memory_kv`).
"""

import einops
import torch
import torch.nn.functional as F  # noqa: N812
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from diffusers.schedulers.scheduling_ddpm import DDPMScheduler
from torch import Tensor, nn

from lerobot.policies.diffusion.modeling_diffusion import DiffusionRgbEncoder, DiffusionSinusoidalPosEmb
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from .configuration_ragdiff import RagDiffConfig
from .sampling import ChunkGuidance, sample_actions

# Cached cross-attention keys/values: one (K, V) pair per decoder block, each (B, heads, T_mem, d_head).
MemoryKV = list[tuple[Tensor, Tensor]]

# `noise_scheduler_type` -> diffusers scheduler, as LeRobot's diffusion policy chooses them.
SCHEDULERS = {"DDPM": DDPMScheduler, "DDIM": DDIMScheduler}


class ObservationTokenizer(nn.Module):
    """Observation window -> context tokens C (B, T_c, d), using LeRobot's own encoders.

    Low-dimensional inputs are linear embeddings; each camera goes through LeRobot's
    `DiffusionRgbEncoder` (ResNet + spatial softmax) and a linear projection to d. With
    `obs_encoder_layers` a transformer encoder then lets the tokens attend to each other.
    """

    def __init__(self, config: RagDiffConfig):
        super().__init__()
        self.config = config
        d = config.d_model
        feature_dims = [config.robot_state_feature.shape[0]]
        if config.env_state_feature:
            feature_dims.append(config.env_state_feature.shape[0])
        self.num_cameras = len(config.image_features)
        if self.num_cameras:
            if config.use_separate_rgb_encoder_per_camera:
                self.rgb_encoder = nn.ModuleList(DiffusionRgbEncoder(config) for _ in range(self.num_cameras))
                image_dim = self.rgb_encoder[0].feature_dim
            else:
                self.rgb_encoder = DiffusionRgbEncoder(config)
                image_dim = self.rgb_encoder.feature_dim
            feature_dims += [image_dim] * self.num_cameras

        if config.obs_token_layout == "per_modality":
            self.embeds = nn.ModuleList(nn.Linear(dim, d) for dim in feature_dims)
            tokens_per_step = len(feature_dims)
        else:  # per_step
            self.embeds = nn.ModuleList([nn.Linear(sum(feature_dims), d)])
            tokens_per_step = 1
        self.num_tokens = config.n_obs_steps * tokens_per_step
        self.pos_emb = nn.Parameter(torch.zeros(1, self.num_tokens, d))
        nn.init.normal_(self.pos_emb, std=0.02)
        self.encoder = None
        if config.obs_encoder_layers:
            layer = nn.TransformerEncoderLayer(d, config.n_heads, config.dim_feedforward, config.dropout,
                                               activation="gelu", batch_first=True, norm_first=True)
            self.encoder = nn.TransformerEncoder(layer, config.obs_encoder_layers, enable_nested_tensor=False)

    def _image_features(self, images: Tensor) -> list[Tensor]:
        """(B, S, N, C, H, W) -> N tensors (B, S, F)."""
        b, s = images.shape[:2]
        if self.config.use_separate_rgb_encoder_per_camera:
            per_camera = einops.rearrange(images, "b s n ... -> n (b s) ...")
            feats = [enc(x) for enc, x in zip(self.rgb_encoder, per_camera, strict=True)]
        else:
            flat = self.rgb_encoder(einops.rearrange(images, "b s n ... -> (b s n) ..."))
            feats = list(einops.rearrange(flat, "(b s n) f -> n (b s) f", b=b, s=s))
        return [einops.rearrange(f, "(b s) f -> b s f", b=b, s=s) for f in feats]

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        feats = [batch[OBS_STATE]]
        if self.config.env_state_feature:
            feats.append(batch[OBS_ENV_STATE])
        if self.num_cameras:
            feats += self._image_features(batch[OBS_IMAGES])
        if self.config.obs_token_layout == "per_modality":
            # (B, S, M, d) -> tokens ordered step-major: step 0's modalities, then step 1's, ...
            tokens = torch.stack([emb(f) for emb, f in zip(self.embeds, feats, strict=True)], dim=2)
            tokens = tokens.flatten(1, 2)
        else:
            tokens = self.embeds[0](torch.cat(feats, dim=-1))
        tokens = tokens + self.pos_emb
        return tokens if self.encoder is None else self.encoder(tokens)


class CrossAttention(nn.Module):
    """Multi-head cross-attention with explicit projections so memory keys/values can be cached."""

    def __init__(self, d_model: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads = n_heads
        self.dropout = dropout
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)

    def _heads(self, x: Tensor) -> Tensor:  # (B, T, h*e) -> (B, h, T, e); view/transpose: hot path
        return x.view(x.shape[0], x.shape[1], self.n_heads, -1).transpose(1, 2)

    def memory_kv(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        return self._heads(self.k_proj(memory)), self._heads(self.v_proj(memory))

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor], mask: Tensor | None = None) -> Tensor:
        q = self._heads(self.q_proj(x))
        k, v = kv
        if q.shape[0] != k.shape[0]:  # one memory shared by several samples of the same observation
            k = k.repeat_interleave(q.shape[0] // k.shape[0], dim=0)
            v = v.repeat_interleave(q.shape[0] // v.shape[0], dim=0)
        if mask is not None:
            mask = mask[:, None, None, :]  # (B, T_mem) -> broadcast over heads and queries
            if mask.shape[0] != q.shape[0]:
                mask = mask.repeat_interleave(q.shape[0] // mask.shape[0], dim=0)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out_proj(out.transpose(1, 2).flatten(2))


class SelfAttention(nn.Module):
    def __init__(self, d_model: int, n_heads: int, dropout: float, causal: bool):
        super().__init__()
        self.n_heads = n_heads
        self.dropout = dropout
        self.causal = causal
        self.qkv_proj = nn.Linear(d_model, 3 * d_model)
        self.out_proj = nn.Linear(d_model, d_model)

    def forward(self, x: Tensor) -> Tensor:
        b, t, _ = x.shape
        q, k, v = self.qkv_proj(x).view(b, t, 3, self.n_heads, -1).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(
            q, k, v, is_causal=self.causal, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out_proj(out.transpose(1, 2).flatten(2))


class DecoderBlock(nn.Module):
    """Pre-norm block: self-attention over action tokens, cross-attention to memory, MLP."""

    def __init__(self, config: RagDiffConfig):
        super().__init__()
        d = config.d_model
        self.norm1 = nn.LayerNorm(d)
        self.self_attn = SelfAttention(d, config.n_heads, config.dropout, config.causal_attn)
        self.norm2 = nn.LayerNorm(d)
        self.cross_attn = CrossAttention(d, config.n_heads, config.dropout)
        self.norm3 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(
            nn.Linear(d, config.dim_feedforward),
            nn.GELU(),
            nn.Dropout(config.dropout),
            nn.Linear(config.dim_feedforward, d),
        )
        self.drop = nn.Dropout(config.dropout)

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor], mask: Tensor | None) -> Tensor:
        x = x + self.drop(self.self_attn(self.norm1(x)))
        x = x + self.drop(self.cross_attn(self.norm2(x), kv, mask))
        return x + self.drop(self.mlp(self.norm3(x)))


class TransformerDenoiser(nn.Module):
    """ε_θ(A^k, k | memory): predicts the noise (or the clean chunk) of a noisy action chunk.

    `memory` is the context C, or [C; P] with retrieved prompt tokens P. `memory_kv` turns it into
    per-block keys and values once; `forward` then runs one denoising step on them.
    """

    def __init__(self, config: RagDiffConfig):
        super().__init__()
        d = config.d_model
        action_dim = config.action_feature.shape[0]
        self.action_embed = nn.Linear(action_dim, d)
        self.action_pos_emb = nn.Parameter(torch.zeros(1, config.horizon, d))
        nn.init.normal_(self.action_pos_emb, std=0.02)
        self.step_embed = nn.Sequential(
            DiffusionSinusoidalPosEmb(d), nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d)
        )
        self.memory_norm = nn.LayerNorm(d)
        self.blocks = nn.ModuleList(DecoderBlock(config) for _ in range(config.n_layers))
        self.out_norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, action_dim)

    def embed_actions(self, actions: Tensor) -> Tensor:
        """Action chunk (B, T, D_a) -> action tokens (B, T, d) in the shared action-token space."""
        return self.action_embed(actions) + self.action_pos_emb[:, : actions.shape[1]]

    def snippet_tokens(self, context: Tensor, actions: Tensor) -> Tensor:
        """Prompt tokens of snippets: their context tokens (B, T_c, d), then their normalised action
        chunks (B, T, D_a) through the action embedding -> (B, T_c + T, d). I-Atten and
        `prompt_training` both build P with this."""
        return torch.cat([context, self.embed_actions(actions)], dim=1)

    def memory_kv(self, context: Tensor, prompt: Tensor | None = None) -> MemoryKV:
        """Keys/values of the cross-attention memory: the context C, or [C; P] with prompt tokens P."""
        memory = context if prompt is None else torch.cat([context, prompt], dim=1)
        memory = self.memory_norm(memory)
        return [block.cross_attn.memory_kv(memory) for block in self.blocks]

    def forward(
        self, noisy_actions: Tensor, timestep: Tensor, kv: MemoryKV, mask: Tensor | None = None
    ) -> Tensor:
        x = self.embed_actions(noisy_actions) + self.step_embed(timestep)[:, None, :]
        for block, block_kv in zip(self.blocks, kv, strict=True):
            x = block(x, block_kv, mask)
        return self.head(self.out_norm(x))


class RagDiffModel(nn.Module):
    """Observation tokenizer + transformer denoiser + diffusers noise scheduler."""

    supports_prompts = True  # cross-attention memory: I-Atten prompt tokens can be added

    def __init__(self, config: RagDiffConfig):
        super().__init__()
        self.config = config
        self.obs_tokenizer = ObservationTokenizer(config)
        self.denoiser = TransformerDenoiser(config)
        if config.noise_scheduler_type not in SCHEDULERS:
            raise ValueError(f"Unsupported noise scheduler type {config.noise_scheduler_type!r}: "
                             f"one of {sorted(SCHEDULERS)}.")
        self.noise_scheduler = SCHEDULERS[config.noise_scheduler_type](
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            clip_sample_range=config.clip_sample_range,
            prediction_type=config.prediction_type,
        )
        self.num_inference_steps = config.num_inference_steps or config.num_train_timesteps
        if config.compile_model:
            # Compile the per-step denoiser call only (the module, and so the checkpoint's keys, stay
            # as they are); dynamic shapes because the batched I-Atten pass doubles the batch.
            self.denoiser.forward = torch.compile(self.denoiser.forward, mode=config.compile_mode, dynamic=True)

    @property
    def context_dim(self) -> int:
        return self.config.d_model

    def context_tokens(self, batch: dict[str, Tensor]) -> Tensor:
        return self.obs_tokenizer(batch)

    def sample_chunk(self, batch: dict[str, Tensor], guidance: ChunkGuidance | None = None, mode: str = "dp",
                     noise: Tensor | None = None, context: Tensor | None = None) -> Tensor:
        """Sample a whole normalised chunk (B, horizon, action_dim) from an observation window."""
        n_obs_steps = batch[OBS_STATE].shape[1]
        if n_obs_steps != self.config.n_obs_steps:
            raise ValueError(f"Expected {self.config.n_obs_steps} observation steps, got {n_obs_steps}.")
        context = self.context_tokens(batch) if context is None else context
        return sample_actions(self, context, guidance, mode, noise=noise)

    def _training_prompts(self, context: Tensor, actions: Tensor, episodes: Tensor | None
                          ) -> tuple[Tensor | None, Tensor | None]:
        """`config.prompt_training`: prompt tokens for a random fraction of the batch, each from its most
        similar sample of another episode, tokenised as I-Atten tokenises a retrieved snippet (context
        tokens, then the chunk through the action embedding). Returns (P, memory mask) or (None, None)."""
        b = context.shape[0]
        if not (self.training and self.config.prompt_training > 0 and b > 1):
            return None, None
        keys = F.normalize(context.detach().mean(1), dim=-1)
        similarity = keys @ keys.T
        other = ~torch.eye(b, dtype=torch.bool, device=context.device)
        if episodes is not None:  # a neighbour from the same episode would all but give the answer away
            ep = episodes.reshape(b)
            other &= ep[:, None] != ep[None, :]
        similarity = similarity.masked_fill(~other, -2.0)
        neighbour = similarity.argmax(1)
        prompted = (torch.rand(b, device=context.device) < self.config.prompt_training) & other.any(1)
        prompt = self.denoiser.snippet_tokens(context[neighbour], actions[neighbour])
        mask = torch.cat([torch.ones_like(context[..., 0], dtype=torch.bool),
                          prompted[:, None].expand(b, prompt.shape[1])], dim=1)
        return prompt, mask

    def compute_loss(self, batch: dict[str, Tensor], return_context: bool = False):
        if OBS_IMAGES not in batch and OBS_ENV_STATE not in batch:
            raise ValueError("The batch needs images or `observation.environment_state`.")
        trajectory = batch[ACTION]
        if trajectory.shape[1] != self.config.horizon:
            raise ValueError(f"Expected an action chunk of {self.config.horizon} steps, got {trajectory.shape[1]}.")
        context = self.context_tokens(batch)
        prompt, mask = self._training_prompts(context, trajectory, batch.get("episode_index"))
        kv = self.denoiser.memory_kv(context, prompt)
        eps = torch.randn_like(trajectory)
        timesteps = torch.randint(
            0, self.noise_scheduler.config.num_train_timesteps, (trajectory.shape[0],), device=trajectory.device
        )
        noisy = self.noise_scheduler.add_noise(trajectory, eps, timesteps)
        pred = self.denoiser(noisy, timesteps, kv, mask)
        target = eps if self.config.prediction_type == "epsilon" else trajectory
        loss = F.mse_loss(pred, target, reduction="none")
        if self.config.do_mask_loss_for_padding:
            if "action_is_pad" not in batch:
                raise ValueError("`do_mask_loss_for_padding=True` needs `action_is_pad` in the batch.")
            mask = (~batch["action_is_pad"]).unsqueeze(-1)
            loss = (loss * mask).sum() / (mask.sum() * loss.shape[-1]).clamp_min(1)
        else:
            loss = loss.mean()
        return (loss, context) if return_context else loss
