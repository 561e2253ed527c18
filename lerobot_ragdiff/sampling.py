"""The reverse-diffusion loop of RAG-Diff (paper eq. 13). It exists once; every sampler mode is a
configuration of it:

    dp             base ε only
    cg             + classifier guidance on A^k (CG-DP), fixed to the training-time constraint
    sr             N unguided chunks in one batch, keep the one with the lowest J (sample-and-rank)
    iatten         ε_base + w_attn(k)·(ε_prompt − ε_base), prompt pass batched with the base pass
    value          + w_value(k)·sqrt(ᾱ)/sqrt(1−ᾱ)·∇J(Â0), J on the Tweedie estimate in physical units
    ragdiff        iatten + value
    ragdiff_guard  ragdiff, then a hard guardrail on the final chunk

Guidance never differentiates through the denoiser: ∇J is taken w.r.t. the Tweedie estimate Â0 (a
detached leaf) and the CG gradient w.r.t. the noisy chunk through the classifier only.
"""

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from .constraints import schedule_weight

MODE_TERMS: dict[str, frozenset] = {
    "dp": frozenset(),
    "cg": frozenset({"cg"}),
    "sr": frozenset({"sr"}),
    "iatten": frozenset({"attn"}),
    "value": frozenset({"value"}),
    "ragdiff": frozenset({"attn", "value"}),
    "ragdiff_guard": frozenset({"attn", "value", "guard"}),
}


@dataclass
class ChunkGuidance:
    """What the policy retrieved and built for one action chunk.

    prompt: prompt tokens P (B, T_p, d), or None.
    prompt_valid: (B,) bool, False where retrieval was judged out of distribution (no I-Atten there).
    cost_fn: J(normalised clean chunk (B·R, H, D), repeats=R) -> (B·R,); sample i belongs to
        observation i // R. None: no explicit preference to guide with.
    classifier_fn: c_ψ(noisy chunk, timestep) -> (B·R,) predicted violation cost (CG-DP).
    guard_fn: hard guardrail on the final normalised chunk.
    term_cost_fns: each value function's own lambda_i J_i, like cost_fn, for `value_term_weights`.
    """

    prompt: Tensor | None = None
    prompt_valid: Tensor | None = None
    cost_fn: Callable[..., Tensor] | None = None
    classifier_fn: Callable[[Tensor, Tensor], Tensor] | None = None
    guard_fn: Callable[[Tensor], Tensor] | None = None
    term_cost_fns: dict[str, Callable[..., Tensor]] | None = None


def clip_per_sample(grad: Tensor, max_norm: float) -> Tensor:
    """Scale each sample's gradient to norm <= max_norm; non-finite entries are zeroed first."""
    grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
    norm = grad.flatten(1).norm(dim=1).clamp_min(1e-12)
    scale = (max_norm / norm).clamp(max=1.0)
    return grad * scale.view(-1, *([1] * (grad.ndim - 1)))


def input_gradient(fn: Callable[[Tensor], Tensor], x: Tensor) -> Tensor | None:
    """∇_x sum(fn(x)) for a fresh leaf copy of x, even under `torch.inference_mode` (as `lerobot-eval`
    runs policies) and `torch.no_grad`. None when fn(x) does not depend on x (nothing to guide with)."""
    with torch.inference_mode(False), torch.enable_grad():
        leaf = x.detach().clone().requires_grad_(True)
        out = fn(leaf)
        if not out.requires_grad:
            return None
        (grad,) = torch.autograd.grad(out.sum(), leaf, allow_unused=True)
    return grad


def tweedie_x0(sample: Tensor, eps: Tensor, alpha_bar: Tensor) -> Tensor:
    """Â0 = (A^k − sqrt(1−ᾱ_k)·ε) / sqrt(ᾱ_k) (paper eq. 6)."""
    return (sample - (1 - alpha_bar).sqrt() * eps) / alpha_bar.sqrt()


class ReverseDiffusion:
    """One reverse-diffusion loop over a model exposing `denoiser.memory_kv`, `denoiser(x, t, kv, mask)`,
    `noise_scheduler` (diffusers) and `num_inference_steps`."""

    def __init__(self, model, reference: bool = False):
        self.model = model
        self.config = model.config
        self.guidance = model.config.guidance
        self.reference = reference

    # --- ε in, ε out, whatever the model predicts -------------------------------------------------
    def _to_eps(self, output: Tensor, sample: Tensor, alpha_bar: Tensor) -> Tensor:
        if self.config.prediction_type == "epsilon":
            return output
        return (sample - alpha_bar.sqrt() * output) / (1 - alpha_bar).sqrt()

    def _from_eps(self, eps: Tensor, sample: Tensor, alpha_bar: Tensor) -> Tensor:
        if self.config.prediction_type == "epsilon":
            return eps
        return tweedie_x0(sample, eps, alpha_bar)

    def sample(self, context: Tensor, guidance: ChunkGuidance | None = None, mode: str = "dp",
               noise: Tensor | None = None, generator: torch.Generator | None = None) -> Tensor:
        """Return a normalised action chunk (B, horizon, action_dim)."""
        if mode not in MODE_TERMS:
            raise ValueError(f"Unknown sampler mode {mode!r}; expected one of {tuple(MODE_TERMS)}")
        guidance = guidance or ChunkGuidance()
        terms = MODE_TERMS[mode]
        if "sr" in terms:
            return self._sample_and_rank(context, guidance, noise, generator)
        chunk = self._loop(context, guidance, terms, noise, generator, repeats=1)
        if "guard" in terms and guidance.guard_fn is not None:
            chunk = guidance.guard_fn(chunk)
        return chunk

    def _sample_and_rank(self, context, guidance, noise, generator) -> Tensor:
        if guidance.cost_fn is None:  # nothing to rank by: one unguided chunk, as dp
            return self._loop(context, guidance, frozenset(), noise, generator, repeats=1)
        n, b = self.guidance.sr_samples, context.shape[0]
        if noise is not None and noise.shape[0] == b:
            noise = noise.repeat_interleave(n, dim=0) if n > 1 else noise
        chunks = self._loop(context.repeat_interleave(n, dim=0), ChunkGuidance(), frozenset(), noise, generator,
                            repeats=n)
        with torch.no_grad():
            cost = guidance.cost_fn(chunks, repeats=n).view(b, n)
        best = cost.argmin(dim=1)
        return chunks.view(b, n, *chunks.shape[1:])[torch.arange(b, device=chunks.device), best]

    def _loop(self, context: Tensor, guidance: ChunkGuidance, terms: frozenset, noise: Tensor | None,
              generator: torch.Generator | None, repeats: int) -> Tensor:
        model, cfg, gcfg = self.model, self.config, self.guidance
        denoiser, scheduler = model.denoiser, model.noise_scheduler
        batch = context.shape[0]
        action_dim = cfg.action_feature.shape[0]
        sample = noise if noise is not None else torch.randn(
            (batch, cfg.horizon, action_dim), dtype=context.dtype, device=context.device, generator=generator
        )
        use_attn = "attn" in terms and guidance.prompt is not None and gcfg.attn_scale != 0
        use_value = "value" in terms and guidance.cost_fn is not None and gcfg.value_scale != 0
        use_cg = "cg" in terms
        if use_cg and guidance.classifier_fn is None:
            raise ValueError("sampler=cg needs the CG classifier, which is trained only when "
                             "`guidance.train_constraint` is set at training time.")

        # Keys/values of the memory are the same at every denoising step: compute them once.
        kv_base = denoiser.memory_kv(context)
        if use_attn and not self.reference:
            kv_pair, mask_pair, valid = self._paired_memory(context, guidance)

        scheduler.set_timesteps(model.num_inference_steps)
        timesteps = scheduler.timesteps
        last = max(len(timesteps) - 1, 1)
        alphas = scheduler.alphas_cumprod.to(device=sample.device, dtype=sample.dtype)
        for i, t in enumerate(timesteps):
            progress = i / last
            alpha_bar = alphas[t]
            step = torch.full((batch,), t, dtype=torch.long, device=sample.device)
            w_attn = gcfg.attn_scale * schedule_weight(gcfg.attn_schedule, progress, gcfg.attn_window) if use_attn else 0.0
            with torch.no_grad():
                if self.reference:
                    # Unoptimised reference: memory keys/values recomputed and the two passes run
                    # separately at every step (what the cached, batched path must reproduce).
                    kv_base = denoiser.memory_kv(context)
                if w_attn != 0.0 and self.reference:
                    eps_base = self._to_eps(denoiser(sample, step, kv_base), sample, alpha_bar)
                    kv_prompt = denoiser.memory_kv(context, self._expand(guidance.prompt, batch))
                    eps_prompt = self._to_eps(denoiser(sample, step, kv_prompt), sample, alpha_bar)
                    valid = self._expand(guidance.prompt_valid, batch, default=True, device=sample.device)
                    eps = eps_base + w_attn * valid.to(sample.dtype).view(-1, 1, 1) * (eps_prompt - eps_base)
                elif w_attn != 0.0:
                    # Base and prompt passes in one batched forward over [A^k; A^k].
                    out = denoiser(torch.cat([sample, sample]), torch.cat([step, step]), kv_pair, mask_pair)
                    eps_base, eps_prompt = self._to_eps(out, torch.cat([sample, sample]), alpha_bar).chunk(2)
                    w = w_attn * valid.to(sample.dtype).view(-1, 1, 1)
                    eps = eps_base + w * (eps_prompt - eps_base)
                else:
                    eps_base = self._to_eps(denoiser(sample, step, kv_base), sample, alpha_bar)
                    eps = eps_base

            if use_value:
                w_value = gcfg.value_scale * schedule_weight(gcfg.value_schedule, progress, gcfg.value_window)
                if w_value != 0.0:
                    x0 = tweedie_x0(sample, eps_base, alpha_bar)
                    grad = self._value_gradient(guidance, x0, repeats)
                    if grad is not None:
                        grad = clip_per_sample(grad, gcfg.grad_clip)
                        eps = eps + w_value * (alpha_bar.sqrt() / (1 - alpha_bar).sqrt()) * grad

            if use_cg:
                w_cg = gcfg.cg_scale * schedule_weight(gcfg.cg_schedule, progress)
                if w_cg != 0.0:
                    grad = input_gradient(lambda x: guidance.classifier_fn(x, step), sample)
                    # Classifier guidance: ε̂ = ε − sqrt(1−ᾱ)·∇ log p(ok | A^k), with log p ∝ −cost.
                    if grad is not None:
                        eps = eps + w_cg * (1 - alpha_bar).sqrt() * clip_per_sample(grad, gcfg.grad_clip)

            model_output = self._from_eps(eps.detach(), sample, alpha_bar)
            sample = scheduler.step(model_output, t, sample, generator=generator).prev_sample
        return sample

    def _value_gradient(self, guidance: ChunkGuidance, x0: Tensor, repeats: int) -> Tensor | None:
        """grad J at the clean-chunk estimate; with `value_term_weights`, the weighted sum of each
        term's own clipped gradient (the caller clips the result as it clips grad J)."""
        weights = self.guidance.value_term_weights
        if not weights or not guidance.term_cost_fns:
            return input_gradient(lambda x: guidance.cost_fn(x, repeats=repeats), x0)
        total = None
        for term, cost_fn in guidance.term_cost_fns.items():
            grad = input_gradient(lambda x: cost_fn(x, repeats=repeats), x0)  # noqa: B023 (called at once)
            if grad is not None:
                grad = weights.get(term, 1.0) * clip_per_sample(grad, self.guidance.grad_clip)
                total = grad if total is None else total + grad
        return total

    @staticmethod
    def _expand(x: Tensor | None, batch: int, default: bool | None = None, device=None) -> Tensor:
        """Per-observation tensors -> per-sample (several samples may share one observation)."""
        if x is None:
            return torch.full((batch,), default, dtype=torch.bool, device=device)
        return x if x.shape[0] == batch else x.repeat_interleave(batch // x.shape[0], dim=0)

    def _paired_memory(self, context: Tensor, guidance: ChunkGuidance):
        """Memory for the batched [base; prompt] forward: the base half holds C padded with masked
        slots to the length of [C; P], so both halves share one tensor shape."""
        denoiser = self.model.denoiser
        batch, t_c = context.shape[0], context.shape[1]
        prompt = self._expand(guidance.prompt, batch)
        t_p = prompt.shape[1]
        valid = self._expand(guidance.prompt_valid, batch, default=True, device=context.device)
        memory = torch.cat([torch.cat([context, torch.zeros_like(prompt)], 1), torch.cat([context, prompt], 1)])
        mask = torch.ones(2 * batch, t_c + t_p, dtype=torch.bool, device=context.device)
        mask[:batch, t_c:] = False
        return denoiser.memory_kv(memory), mask, valid


def sample_actions(model, context: Tensor, guidance: ChunkGuidance | None = None, mode: str = "dp",
                   noise: Tensor | None = None, generator: torch.Generator | None = None,
                   reference: bool = False) -> Tensor:
    return ReverseDiffusion(model, reference=reference).sample(context, guidance, mode, noise, generator)
