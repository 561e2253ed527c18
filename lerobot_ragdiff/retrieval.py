"""Retrieval and prompting: PrefMem attached to a policy, queried per chunk, and written back to.

`Retrieval` holds the memory and its encoders, queries it with an observation window (or an
instruction), turns retrieved snippets into I-Atten prompt tokens through the base's own tokenizer and
action embedding, and keeps the preferences a user states during an episode, which the δ rule writes
into the memory (paper §IV-C d).
"""

import dataclasses

import numpy as np
import torch
from torch import Tensor, nn

from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from .configuration_ragdiff import RagDiffConfig
from .memory.encoders import PolicyEncoder, make_text_encoder, make_window_encoder
from .memory.store import PrefMem
from .normalization import PolicyStatistics
from .preference_codecs import decode_batch
from .preferences import Preference


def with_strictest_limit(nearest: Preference, retrieved: list[Preference]) -> Preference:
    """The nearest entry's preference with the lowest force limit among the retrieved entries."""
    limits = [p.force_threshold for p in retrieved if p.force_threshold is not None]
    return dataclasses.replace(nearest, force_threshold=min(limits)) if limits else nearest


class Retrieval:
    """PrefMem for one policy's base `model` (a `RagDiffModel`, or a wrapped U-Net) and statistics.

    `stated` maps a sample (an env of a vectorised batch) to the preference stated for it this episode.
    """

    def __init__(self, config: RagDiffConfig, stats: PolicyStatistics, model: nn.Module):
        self.config, self.stats, self.model = config, stats, model
        self._memory: PrefMem | None = None
        self._encoders = None  # (window encoder, text encoder or None) of the attached memory
        self.reset()

    def reset(self) -> None:
        """Forget the episode's stated preferences and last query."""
        self.stated: dict[int, Preference] = {}
        self.last: dict | None = None  # the last chunk's retrieval (`retrieve`'s result)

    # --- the memory -----------------------------------------------------------------------------------
    @property
    def memory(self) -> PrefMem | None:
        """The attached PrefMem (loaded from `config.memory.path` / `repo_id` on first use), or None."""
        if self._memory is None and self.config.memory.source:
            cfg = self.config.memory
            self.attach(PrefMem.from_pretrained(cfg.source, revision=cfg.revision, index_kind=cfg.index,
                                                faiss_min_entries=cfg.faiss_min_entries))
        return self._memory

    def attach(self, memory: PrefMem) -> None:
        """Use `memory`, after checking it was built with this policy's window encoder and feature shapes."""
        window_encoder = make_window_encoder(self.config.memory, self)
        shapes = {k: ft.shape for k, ft in self.config.input_features.items()
                  if k in (OBS_STATE, OBS_ENV_STATE) or k in self.config.image_features}
        shapes[ACTION] = self.config.action_feature.shape
        memory.check_compatible(window_encoder.name, window_encoder.fingerprint, shapes)
        self._memory = memory
        previous = self._encoders[1] if self._encoders is not None else None
        self._encoders = (window_encoder, make_text_encoder(self.config.memory, window_encoder, previous))

    @property
    def window_encoder(self):
        """The attached memory's window encoder (None before a memory is attached)."""
        return None if self._encoders is None else self._encoders[0]

    # --- windows and tokens ---------------------------------------------------------------------------
    def raw_window(self, window: dict[str, Tensor]) -> dict[str, Tensor]:
        """Normalised window (as the model sees it) -> physical units (as the memory stores it)."""
        raw = {k: self.stats.unnormalize(window[k], k) for k in (OBS_STATE, OBS_ENV_STATE) if k in window}
        for i, key in enumerate(self.config.image_features):
            raw[key] = self.stats.unnormalize(window[OBS_IMAGES][:, :, i], key)
        return raw

    def context_tokens_from_raw(self, raw: dict[str, Tensor]) -> Tensor:
        """Context tokens of physical-unit windows {key: (B, T_o, ...)} (memory snippets, queries)."""
        device = next(self.model.parameters()).device
        window = {k: self.stats.normalize(raw[k].to(device).float(), k) for k in (OBS_STATE, OBS_ENV_STATE) if k in raw}
        if self.config.image_features:
            images = []
            for key in self.config.image_features:
                img = raw[key].to(device)
                if img.dtype == torch.uint8:
                    img = img.float() / 255.0
                    if img.shape[-1] == 3:  # stored HWC
                        img = img.movedim(-1, -3)
                images.append(self.stats.normalize(img, key))
            window[OBS_IMAGES] = torch.stack(images, dim=2)
        return self.model.context_tokens(window)

    def prompt_tokens(self, snippet: dict[str, Tensor]) -> Tensor:
        """I-Atten prompt tokens P from retrieved snippets {key: (B, N, T, ...)}: the snippets' windows
        through the base's own observation tokenizer, their actions through its action embedding."""
        b, n = snippet[ACTION].shape[:2]
        flat = {k: v.flatten(0, 1) for k, v in snippet.items()}
        obs_tokens = self.context_tokens_from_raw(flat)
        actions = self.stats.normalize(flat[ACTION].to(obs_tokens.device).float(), ACTION)
        tokens = self.model.denoiser.snippet_tokens(obs_tokens, actions)
        return tokens.reshape(b, n * tokens.shape[1], tokens.shape[2])

    # --- queries --------------------------------------------------------------------------------------
    def query_key(self, window: dict[str, Tensor], context: Tensor | None = None) -> np.ndarray:
        encoder = self._encoders[0]
        if context is not None and isinstance(encoder, PolicyEncoder):
            return encoder.key_from_context(context)  # the sampler's own context tokens: no re-encoding
        return encoder.encode_windows(self.raw_window(window))

    def retrieve(self, window: dict[str, Tensor], tasks: list[str] | None = None,
                 context: Tensor | None = None) -> dict | None:
        """Query PrefMem with the observation window (or, given instructions and a text encoder, with
        the instruction): returns entry indices (B, N), similarities and the top entries' preferences
        (kept as `last`), or None without a memory."""
        memory = self.memory
        if memory is None:
            self.last = None
            return None
        text_encoder = self._encoders[1]
        top_n = min(self.config.memory.top_n, len(memory))
        if tasks is not None and text_encoder is not None and any(tasks) and (
                memory.text_embeddings is not None or getattr(text_encoder, "supports_text", False)):
            result = memory.query_text(text_encoder.encode_texts(list(tasks)), top_n)
        else:
            result = memory.query(self.query_key(window, context), top_n)
        preferences = [memory.preferences[int(i)] for i in result.indices[:, 0]]
        if self.config.memory.force_limit_from == "strictest":
            preferences = [with_strictest_limit(p, [memory.preferences[int(j)] for j in row])
                           for p, row in zip(preferences, result.indices, strict=True)]
        self.last = {"indices": result.indices, "scores": result.scores, "preferences": preferences}
        return self.last

    def prompt(self, retrieved: dict | None, device: torch.device) -> tuple[Tensor, Tensor]:
        """I-Atten's prompt tokens (B, T_p, d) of a retrieval and where they are valid (B,): False where the
        top similarity is below `memory.ood_threshold` (out of distribution: no I-Atten there)."""
        mode = self.config.sampler
        if not getattr(self.model, "supports_prompts", False):
            raise ValueError(f"sampler={mode} needs I-Atten, which a wrapped `diffusion` (U-Net) base cannot "
                             "do (no cross-attention); use dp, cg, sr or value.")
        if retrieved is None:
            raise ValueError(f"sampler={mode} needs a memory: set --policy.memory.path or repo_id")
        tokens = self.prompt_tokens(self.memory.snippet(retrieved["indices"]))
        valid = torch.as_tensor(retrieved["scores"][:, 0] >= self.config.memory.ood_threshold, device=device)
        return tokens, valid

    # --- stated preferences and the δ rule --------------------------------------------------------------
    def observe_stated(self, vectors: Tensor) -> bool:
        """Read the preferences stated through `observation.preference`; True if any is new."""
        changed = False
        for i, pref in enumerate(decode_batch(vectors, self.config.guidance.preference_codec)):
            if pref is not None and self.stated.get(i) != pref:
                self.stated[i] = pref
                changed = True
        return changed

    def can_remember(self, rows: list[int]) -> bool:
        """Whether `remember_stated` of `rows` would write anything: a memory and statements."""
        return self.memory is not None and bool(rows)

    @torch.no_grad()
    def remember_stated(self, window: dict[str, Tensor], chunk: Tensor, rows: list[int]) -> dict | None:
        """Write the stated preferences of `rows` into the memory for the normalised `window` and the
        normalised `chunk` planned from it: the nearest entries' preference is overwritten when their
        similarity >= `memory.delta`, else a new entry is appended with this window and chunk as its
        snippet. Returns the memory's last update record."""
        memory = self.memory
        keys = self.query_key(window)
        raw = self.raw_window(window)
        actions = self.stats.unnormalize(chunk, ACTION)
        record = None
        for i in rows:
            if i >= keys.shape[0]:
                continue
            snippet = {k: v[i].cpu().numpy() for k, v in raw.items()}
            snippet[ACTION] = actions[i].cpu().numpy()
            record = memory.update(keys[i], self.stated[i], self.config.memory.delta, self.config.memory.top_n,
                                   window=snippet)
        if self.config.memory.persist_updates and self.config.memory.path:
            memory.save(self.config.memory.path)
        return record
