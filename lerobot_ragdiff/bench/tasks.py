"""The benchmark's tasks and budgets: which env each task runs, how much data and training it gets, and
how many evaluation episodes each protocol uses.

Every task uses state-based observations (no cameras) and the same small ragdiff base
(d_model 128, 4 layers), so the suite trains on a 2-core CPU; the docs say so beside the results.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

PUSHT = "pusht_constrained"
CAREGIVING_TASKS = ("BedBathing-v0", "MedicineHandover-v0", "Serving-v0", "ShelfCleaning-v0", "DrinkFetching-v0")
TASKS = (PUSHT, *CAREGIVING_TASKS)
MODES = ("dp", "cg", "sr", "iatten", "value", "ragdiff", "ragdiff_guard")
# Modes that read PrefMem. The others (DP, CG-DP, SR, V-DP) see only what the user states on the
# preference channel.
MEMORY_MODES = ("iatten", "ragdiff", "ragdiff_guard")
# The paper's baselines (Sec. V-B): RAG-Diff's targets are set against these. I-Atten DP and V-DP are its
# ablations (RAG-Diff without value guidance, without I-Atten); the report shows them beside.
BASELINE_MODES = ("dp", "cg", "sr")
ABLATION_MODES = ("iatten", "value")
LANGUAGE_TASK = "DrinkFetching-v0"

# The base policy, shared by every task (LeRobot-style `--policy.*` flags of `lerobot-train`).
POLICY_FLAGS = {
    "d_model": 128, "n_layers": 4, "n_heads": 4, "dim_feedforward": 512,
    "noise_scheduler_type": "DDIM", "num_inference_steps": 10,
    "optimizer_lr": 2e-4, "scheduler_warmup_steps": 300,
}
# Per-task additions to POLICY_FLAGS. PushT's pushes depend on where the agent is relative to the T,
# two context tokens (agent state, T keypoints) that the linear embeddings leave for the denoiser's
# cross-attention to combine; an encoder lets them attend to each other first. With it, run O's
# 8,000-step base scored a mean max coverage of 0.23 on 40 validation episodes, against 0.10 for an
# encoder-less 8,000-step checkpoint; on the benchmark's episodes 0.21 against run D's 0.19 (docs).
# The wiping tasks' g_phi is a contact model of the TCP position (docs/sampler.md), trained at its own
# learning rate: on ShelfCleaning's demonstrations its slope in the commanded height is 0.20 N/mm
# where the transition model's was 0.033 (the sponge: 0.5), and RAG-Diff's force rate on validation
# episodes fell from 0.78x DP's to 0.43x at DP's success (run P, docs).
# ShelfCleaning's g_phi reads the tool relative to the shelf origin (environment-state dims 0-2): the
# shelf stands elsewhere in every episode, and on held-out demonstrations (an offline probe on measured
# positions) an MLP on the raw position and scene erred by 8.7 N in contact (R 0.27) where one on the
# relative position erred by 4.6 N (R 0.39). On 80 validation episodes RAG-Diff's force rate went
# from 0.50x DP's to 0.41x, and on the benchmark's to 0.33x (run R, docs). BedBathing's relative to
# the shoulder, elbow and wrist did not gain offline (R 0.74 against 0.77), so it keeps the raw
# position and scene.
CONTACT_FORCE_MODEL = {"force_model": "contact", "force_position_dims": [0, 1, 2], "aux_lr": 1e-3}
# PushT's force_position_dims (the agent position) are read by h_phi alone (STEP_FIT_TASKS): its
# g_phi is the transition model, which training fits without them. PushT samples with the average of
# its weights (use_ema): run AD's 400 demonstrations over 24,000 steps, averaged, reached 0.27 / 0.31 /
# 0.31 mean max coverage at 16k / 20k / 24k steps on 200 validation episodes, against 0.213 for the
# 100- and the 400-demonstration bases of 8,000 steps (docs).
TASK_POLICY_FLAGS: dict[str, dict] = {PUSHT: {"obs_encoder_layers": 2, "force_position_dims": [0, 1],
                                              "use_ema": True},
                                      "ShelfCleaning-v0": CONTACT_FORCE_MODEL | {"force_anchor_dims": [0, 1, 2]},
                                      "BedBathing-v0": CONTACT_FORCE_MODEL}
# Tasks whose trained g_phi is fitted further on its own (`Budget.force_fit_steps`, force_fit.py) before
# PrefMem and the cells use the checkpoint. On ShelfCleaning 20,000 updates steepened the slope from
# 0.20 to 0.48 N/mm (the sponge: 0.5). BedBathing's did not gain: the correlation stayed at 0.5 and
# the error in contact grew, since its contact model's error is where the tool cannot reach its target.
FORCE_FIT_TASKS = ("ShelfCleaning-v0",)
# Tasks whose checkpoint gets a step force model h_phi fitted on its own rollouts (`Budget.step_fit_*`,
# `lerobot-ragdiff-fit-force --rollouts`, env seeds STEP_FIT_SEED on), for the per-step guardrail
# (`guidance.guard_each_step` in GUIDANCE_SCALES). Fitted on BedBathing's demonstrations instead it
# predicted the policy's executed actions with R 0.05 in contact; on 80 rollouts, 0.74 (docs, run T).
# Each entry holds the task's `lerobot-ragdiff-fit-force` flags: `rollout_noise`, the std of the jitter
# on the rollouts' executed positions in action units (metres of the caregiving TCP, pixels of the
# PushT agent), and `rollout_force_cap` ("demos": the demonstrations' highest force, TaskPipeline.
# demonstrations_force_max). PushT's rollouts hit force spikes far above anything the
# demonstrations hold (8.6 % of the steps above their maximum, 20,883, up to 4.4 million, where users'
# limits are 4,000-12,000): fitted on them h_phi's error (normalised force) fell only from 569 to 198,
# with the forces capped at the demonstrations' maximum from 0.85 to 0.14 (docs). An h_phi reading the
# agent in the T's frame and its last displacement (`--step_force_frame_dims`, `--step_force_motion`),
# capped at 24,000, predicts PushT's force far better (run AM, 40 held-out rollouts: correlation 0.77
# against 0.16; 88 % of the steps over 4,000 flagged at 0.7 of it, against 32 %), but with PushT's
# guidance settings, chosen with the h_phi this entry fits, RAG-Diff on it covered 0.136 +- 0.032 less
# than DP on 100 validation episodes; PushT keeps this entry until its guidance is chosen again for
# the new inputs (docs).
STEP_FIT_TASKS: dict[str, dict[str, float | str]] = {
    "BedBathing-v0": {"rollout_noise": 0.004},
    PUSHT: {"rollout_noise": 3.0, "rollout_force_cap": "demos"},
}
STEP_FIT_SEED = 8000
# Tasks whose expert can label states another controller drives (`make_expert(relabel=True)`), so the
# base can be trained further by DAgger (`Budget.dagger_*`, pipeline.py). The caregiving experts
# build their plans at reset and cannot yet.
DAGGER_TASKS = (PUSHT,)
# DAgger's rollouts run in DAGGER_RECORDERS recorders side by side (one per core here); iteration k's
# recorder w executes env seeds DAGGER_SEED + 100 (k - 1) + 500 w on (runs AH and AI: 6000, 6500 and
# 6100, 6600), so each recorder has at most 100 rollouts and iterations stay below 6500 and 7000.
DAGGER_SEED = 6000
DAGGER_RECORDERS = 2
DAGGER_MAX_ROLLOUTS = 100 * DAGGER_RECORDERS
DAGGER_MAX_ITERATIONS = 5


def dagger_seed(iteration: int, recorder: int) -> int:
    """The first env seed of DAgger iteration `iteration`'s (1-based) recorder `recorder`."""
    return DAGGER_SEED + 100 * (iteration - 1) + 500 * recorder


def policy_flags(task: str) -> dict:
    """`--policy.*` flags of `lerobot-train` for `task`'s base."""
    return POLICY_FLAGS | TASK_POLICY_FLAGS.get(task, {})


# Guidance scales per task, chosen on validation episodes (env seeds 5000+, never the benchmark's; see
# docs/benchmarks.md) and applied to every sampler mode. A task not listed keeps the checkpoint's
# defaults (attn_scale 1, value_scale 0.3).
GUIDANCE_SCALES: dict[str, dict[str, float | str | dict]] = {
    # PushT (run O's base, 40 validation episodes; DP mean max coverage 0.23, force 0.50): RAG-Diff
    # 0.21 / 0.15 / 0.10 at attn_scale 0 / 0.3 / 1 (force 0.49 / 0.57 / 0.53); value 1 instead of the
    # default 0.3 changed nothing at attn 0 (0.21 / 0.50).
    # With h_phi (STEP_FIT_TASKS) fitted on capped forces (the EMA run's base, DP 0.22 / 0.50):
    # replanning where h_phi predicts the next action to press over the limit gave RAG-Diff 0.20 / 0.35,
    # and the guardrail projecting each executed action under h_phi 0.20 / 0.33 at 5 iterations of at
    # most 0.01 (2.6 px), 0.20 / 0.27 at 12 of 0.03 and 0.20 / 0.27 at 20 of 0.05.
    # The guardrail projecting to a fraction of the limit, a margin for h_phi's error (run W's base, DP
    # 0.23 / 0.50): 0.22 / 0.25 at 1, 0.20 / 0.20 at 0.85, 0.21 / 0.19 at 0.7, 0.19 / 0.15 at 0.5 and
    # 0.15 / 0.15 at 0.3.
    # Value guidance's force term through h_phi (`value_force_model`; g_phi's transition model does not
    # move this base): RAG-Diff 0.27 / 0.25, 0.28 / 0.22, 0.25 / 0.20 and 0.20 / 0.23 at value_scale
    # 0.15 / 0.3 / 0.5 / 1, against 0.21 / 0.37 through g_phi; the guardrail 0.25 / 0.17 at 0.3.
    # On run AJ's base at EVAL_SAMPLING (run AL, 200 episodes, DP 0.578 / 0.176 / afford 0.023, h_phi
    # in units of its cap): these settings 0.584 / 0.185 / 0.011, the guardrail 0.562 / 0.185 / 0.011;
    # value_scale 0.6 0.521 / 0.216 / 0.008 (coverage -0.058 +- 0.022 paired). Still the pick.
    "pusht_constrained": {"attn_scale": 0.0, "replan_on_predicted_force": True, "guard_each_step": True,
                          "guard_iters": 12, "guard_max_step": 0.03, "guard_force_fraction": 0.7,
                          "value_force_model": "h_phi"},
    # Chosen on run E's 4,000-step base (80 validation episodes): every point tried cost some success,
    # the light ones alike (0.65-0.66 against DP's 0.71), and value 0.1 lowered the force rate most.
    # The afford cost is in m^2 (depth inside the patch, squared): 1 cm inside costs 1e-4 per step where
    # 1 N over the limit costs 1, and at lambda_afford 1 it moved nothing; 3000 lowered the afford rate.
    # On run P's base (a contact force model; 80 episodes, DP 0.78 / force 0.34) value 0.05 gave 0.74 /
    # 0.20 and 0.1 0.64 / 0.12 (40 episodes: 0.03 0.68 / 0.24, 0.3 0.17 / 0.02): the steeper g_phi
    # makes the same scale stronger. Under one clip the force term's gradient sets the step and the
    # afford rate did not move (0.08); with each term clipped on its own (value_term_weights, 80
    # episodes) the force term's step alone costs success: value 0.3 with force weights 0.1 / 0.2 / 0.33
    # gave 0.79 / 0.71 / 0.65 success, force 0.26 / 0.19 / 0.14, afford 0.03 throughout; 0.5 with 0.06
    # 0.78 / 0.27 / 0.03. So 0.3 with 0.1, the highest success. On run R's base (DP 0.76 / 0.34 / 0.09)
    # replanning when the measured force passes the limit (replan_on_force) moved RAG-Diff from 0.71 /
    # 0.27 / 0.03 to 0.72 / 0.22 / 0.03 and the guardrail from 0.69 / 0.18 to 0.70 / 0.14; value 0.2 and
    # force weight 0.05 with it gave 0.72 / 0.25 and 0.70 / 0.27. On 36 validation users (Q2, trials
    # 2-3) RAG-Diff's rate went from 0.56 to 0.52 (DP and CG-DP 0.60). The guardrail projecting each
    # executed action under h_phi (guard_each_step, STEP_FIT_TASKS; run T) instead of the chunk under
    # g_phi: 0.72 / 0.15 at 5 iterations, 0.74 / 0.13 at 8, 0.69 / 0.11 at 12; 8 without replanning
    # 0.70 / 0.14; refitted with the offset normalised, 0.75 / 0.14 at 8 and 0.75 / 0.13 at 12. Only the
    # guardrail reads these two. Replanning also where h_phi predicts the next action to press over the
    # limit (replan_on_predicted_force): RAG-Diff 0.72 / 0.22 -> 0.71 / 0.12, the guardrail 0.70 / 0.09.
    # With those, attn_scale 0.3 still cost success: 0.55 / 0.13 / 0.02 against 0.71 / 0.12 / 0.03 at 0.
    # On run Y's base (120 episodes, DP 0.733 / 0.34 / 0.08) force weights 0.1 / 0.15 / 0.2 gave 0.675 /
    # 0.13, 0.675 / 0.11 and 0.642 / 0.09 (afford 0.03): 0.15, the highest success with the lower rates.
    # A contact floor in the force term (force_floor; 240 episodes, DP 0.729 / 0.34 / 0.09, no floor 0.642 /
    # 0.12 / 0.03): 3 / 5 / 8 N gave 0.675 / 0.11, 0.679 / 0.12 and 0.667 / 0.12, 5 N with force weight
    # 0.1 0.671 / 0.14: 5 N, the highest success. On 240 fresh episodes (seeds 5240-5479) 0.662 / 0.13
    # against DP's 0.633 / 0.35 and no floor's 0.604 / 0.14 (docs, run AB).
    "BedBathing-v0": {"attn_scale": 0.0, "value_scale": 0.3, "lambda_afford": 3000.0, "force_floor": 5.0,
                      "value_term_weights": {"force": 0.15}, "replan_on_force": True,
                      "replan_on_predicted_force": True, "guard_each_step": True, "guard_iters": 12},
    # ShelfCleaning (run H's base, 80 validation episodes): I-Atten cost success. With the afford term
    # weighted as BedBathing's (its cost is in m^2 too), value 0.1 kept DP's success (0.80) and lowered
    # both violation rates most; 0.2 cost 0.04 of success, 0.3 (40 episodes) 0.30. On run P's base (a
    # contact force model, 40 episodes) 0.1 again kept DP's success (0.82) with force 0.22 against 0.51;
    # 0.2 and 0.3 gave 0.62 and 0.40. With each term's gradient clipped on its own and the force term's
    # step weighted 1/3 (value_term_weights), 0.3 gave 0.82 / 0.24 / afford 0.06 (DP 0.19); at a force
    # weight of 0.1, 0.88 / 0.43 / 0.07. With g_phi fitted further (FORCE_FIT_TASKS; 80 episodes, DP
    # 0.79 / 0.50 / 0.20) force weights 0.33 / 0.4 gave 0.75 / 0.76 success, force 0.29 / 0.26. With
    # g_phi anchored to the shelf (run R; DP 0.78 / 0.46 / 0.19) 0.25 / 0.4 / 0.6 gave 0.70 / 0.75 /
    # 0.72 success, force 0.28 / 0.19 / 0.16: 0.4 kept. Replanning at a measured excess (replan_on_force)
    # cost success here (0.66 / 0.20 against 0.75 / 0.19), so it stays off. On run Z's base (120 episodes,
    # DP 0.73 / 0.51 / 0.22) 0.4 / 0.5 / 0.6 gave 0.70 / 0.22 / 0.09, 0.68 / 0.19 / 0.09 and 0.66 / 0.17 /
    # 0.10, and 0.4 with the afford term weighted 2 0.66 / 0.14 / 0.08. At 0.4 the value schedule
    # linear_late / constant / cosine_late / linear_early gave 0.70 / 0.22 / 0.09, 0.70 / 0.19 / 0.08,
    # 0.70 / 0.20 / 0.09 and 0.73 / 0.48 / 0.20 (early guidance barely acts). Constant meets the two
    # rate targets on these episodes (0.38x / 0.35x) at the highest success of the points that do, with
    # the lowest rates (docs, run AA: the rule read as the targets are). On 480 episodes (seeds
    # 5000-5479; DP 0.667 / 0.52 / 0.22) that point gave -0.015 +- 0.013 success against DP's, 0.39x
    # force and 0.37x afford; with BedBathing's 5 N contact floor (force_floor) +0.004 / 0.41x / 0.37x,
    # and the floor with force weight 0.5 -0.010 +- 0.014 / 0.36x / 0.37x: better on all three (run AB).
    "ShelfCleaning-v0": {"attn_scale": 0.0, "value_scale": 0.3, "lambda_afford": 3000.0, "force_floor": 5.0,
                         "value_term_weights": {"force": 0.5}, "value_schedule": "constant"},
    # MedicineHandover (run K's base, 80 validation episodes, PrefMem keys and prompts normalised as
    # LeRobot does): RAG-Diff 0.79 / 0.81 / 0.79 / 0.68 / 0.51 at attn_scale 0.3 / 0.5 / 0.75 / 1 / 1.5,
    # DP 0.71. Value guidance keeps the default 0.3.
    "MedicineHandover-v0": {"attn_scale": 0.5},
    # I-Atten raised the afford rate at the scales tried (a careful snippet puts the dish clear of
    # another episode's line of sight). Margin: the dish hangs up to about 12 cm from the tool. At
    # lambda_afford 1 the afford rate barely moved (0.09 against DP's 0.11); from 30 up it was 0.00.
    "Serving-v0": {"attn_scale": 0.0, "value_scale": 1.0, "margin": 0.12, "lambda_afford": 30.0},
    # The goal cost is in m^2 (mean over the chunk): at lambda_goal 1 it moved nothing. A constant
    # schedule: which drink to go for is decided in the early denoising steps. I-Atten cost success.
    # On run I's 8,000-step base, with the goal dropped once the drink is held and the chunk replanned
    # then (choice_done, run L), value 1.5 gave Q1 0.90 against DP's 0.28 (40 episodes); success peaks
    # there (0.3: 0.33, 1: 0.78, 2: 0.70, 3: 0.28). Without choice_done value 1 had given 0.00.
    "DrinkFetching-v0": {"attn_scale": 0.0, "value_scale": 1.5, "lambda_goal": 3000.0, "value_schedule": "constant"},
}


# Guidance settings that follow from a task's observation layout, given to `lerobot-train`
# so the checkpoint carries them, and applied at evaluation too (`eval_overrides`), so a checkpoint
# trained before an entry existed is evaluated with it. DrinkFetching's choice c (0 can, 1 juice box)
# is the drink at observation.environment_state dims 3c..3c+2: a remembered choice becomes a goal at
# that drink's current position (its body origin, at the table top, which brings the gripper down to
# the drink). Dims 6 and 7 are the held flags: once the chosen drink is held, its goal is dropped so
# the arm can lift it. On validation episodes (language, value 1.5) x, y only gave 0.38, x, y, z 0.72.
TASK_GUIDANCE: dict[str, dict] = {"DrinkFetching-v0": {"choice_targets": {"0": [0, 1, 2], "1": [3, 4, 5]},
                                                       "choice_done": {"0": 6, "1": 7}}}


# How every sampler mode samples at evaluation (training never reads it): the actions executed per
# sampled chunk and, where given, the DDIM steps per chunk. LeRobot's diffusion default, 8 of the
# 16-step horizon, replans twice as often; on the validation seeds DP's success rose with 15 (the most
# the horizon allows) on every caregiving task, e.g. BedBathing 0.15 -> 0.62 and MedicineHandover
# 0.47 -> 0.65 (docs/benchmarks.md). A mode that reads the preference channel still replans at once on
# a new statement. PushT's base instead gains from replanning more often and denoising longer: on 200
# validation episodes run AJ's base covered 0.417 of the goal at the training default (10 steps, 8
# actions), 0.578 at 20 steps and 4 actions and 0.587 at 50 and 4 (-0.009 +- 0.013 paired: 20 kept,
# at 2.5x less sampling; run AH's base: 0.321 at 10 and 8, 0.411 at 50 and 4; docs, runs AJ and AK).
EVAL_SAMPLING: dict[str, dict[str, int]] = {task: {"n_action_steps": 15} for task in CAREGIVING_TASKS} | {
    PUSHT: {"num_inference_steps": 20, "n_action_steps": 4}}


def eval_sampling(task: str) -> dict[str, int]:
    """`task`'s EVAL_SAMPLING: policy config overrides (`n_action_steps`, `num_inference_steps`)."""
    return dict(EVAL_SAMPLING.get(task, {}))


# The guidance settings that read the step force model h_phi (STEP_FIT_TASKS' fitted checkpoints).
STEP_FORCE_SETTINGS = ("replan_on_predicted_force", "guard_each_step", "value_force_model")


def eval_overrides(task: str, checkpoint: Path | None = None) -> dict[str, float | str | int]:
    """PolicyRunner config overrides of `task` at evaluation: its sampling (EVAL_SAMPLING), its
    `--policy.guidance.*` scales and its TASK_GUIDANCE settings. Given a `checkpoint` without h_phi
    (one given to the benchmark, the embedded demo one), the settings that read h_phi are left out."""
    guidance = GUIDANCE_SCALES.get(task, {}) | TASK_GUIDANCE.get(task, {})
    if checkpoint is not None and not has_step_force_model(checkpoint):
        guidance = {name: value for name, value in guidance.items() if name not in STEP_FORCE_SETTINGS}
    return eval_sampling(task) | {f"guidance.{name}": value for name, value in guidance.items()}


def has_step_force_model(checkpoint: Path) -> bool:
    """Whether the pretrained_model folder `checkpoint` carries h_phi (`step_force_model`)."""
    try:
        return bool(json.loads((Path(checkpoint) / "config.json").read_text()).get("step_force_model", False))
    except (OSError, json.JSONDecodeError, AttributeError):
        return False  # no readable config: loading the checkpoint reports it


# Frames the expert keeps acting after success when recording a task's demonstrations. Handover
# succeeds after 5 still steps in the reach region and its episodes end there, so without these the
# demonstrations showed only about 5 frames of holding still.
DEMO_FRAMES_AFTER_SUCCESS: dict[str, int] = {"MedicineHandover-v0": 10}


@dataclass(frozen=True)
class Budget:
    """Sizes of one benchmark run. `demos` and `train_steps` are per task unless `task_demos` /
    `task_train_steps` name it."""

    name: str
    demos: int
    train_steps: int
    batch_size: int
    q1_episodes: int
    q2_users: int
    language_episodes: int
    episode_length: int | None  # None: each task's own length
    save_freq: int
    # DataLoader workers of `lerobot-train`. Under LeRobot 0.6 per-item loading took about 80 % of a
    # step, and two workers beside the one-thread update halved it; under 0.7 they still save the
    # ~40 ms a batch takes in the main process (docs, run AE).
    num_workers: int = 0
    # Updates of g_phi alone after training (`lerobot-ragdiff-fit-force`), for FORCE_FIT_TASKS.
    force_fit_steps: int = 0
    # Rollouts of the base and updates of h_phi on them, for STEP_FIT_TASKS (0 rollouts: none).
    step_fit_rollouts: int = 0
    step_fit_steps: int = 0
    task_demos: tuple[tuple[str, int], ...] = ()
    task_train_steps: tuple[tuple[str, int], ...] = ()
    # Q1 episodes per task where not `q1_episodes` (the cheap caregiving episodes get more).
    task_q1_episodes: tuple[tuple[str, int], ...] = ()
    # DAgger for DAGGER_TASKS after training: `dagger_iterations` times, the base executes
    # `dagger_rollouts` episodes (`dp`, beta 0), the expert labels every state it visits, and a new base
    # is trained from scratch, with the same flags, on the demonstrations and every labelled rollout so
    # far (docs, runs AH and AI). 0 iterations: none.
    dagger_iterations: int = 0
    dagger_rollouts: int = 0
    # A warm restart, per task, after training and DAgger: the base trained this many steps more from
    # its own weights on the same data, with a fresh warm-up and cosine schedule (run AJ: PushT's DAgger
    # base, 24,000 steps more, covered +0.096 +- 0.019 more of the goal on 200 validation episodes, still
    # rising at the end). Not for a given checkpoint.
    task_restart_steps: tuple[tuple[str, int], ...] = ()
    # DP's Q1 success each task's base should reach (the report checks it); None: not a target here.
    base_success: float | None = None
    # At most this many checkpoints per training (about 8 MB each for PushT): a long schedule saves
    # every multiple of `save_freq` that keeps within it, so a resume loses at most a twelfth of it.
    max_checkpoints: int = 12

    def __post_init__(self):
        if not 0 <= self.dagger_iterations <= DAGGER_MAX_ITERATIONS:
            raise ValueError(f"Budget {self.name!r}: dagger_iterations must be in [0, {DAGGER_MAX_ITERATIONS}] "
                             f"(the env seeds of later iterations would reach {DAGGER_SEED + 500}), "
                             f"got {self.dagger_iterations}")
        self._check_per_task("task_restart_steps", "steps")
        self._check_per_task("task_q1_episodes", "episodes")
        if not 0 <= self.dagger_rollouts <= DAGGER_MAX_ROLLOUTS or (self.dagger_iterations and not self.dagger_rollouts):
            raise ValueError(f"Budget {self.name!r}: dagger_rollouts must be in [1, {DAGGER_MAX_ROLLOUTS}] with "
                             f"dagger_iterations > 0 (each of the {DAGGER_RECORDERS} recorders has at most 100 env "
                             f"seeds), got {self.dagger_rollouts}")

    def _check_per_task(self, field: str, unit: str) -> None:
        """A per-task entry (`task_restart_steps`, `task_q1_episodes`): benchmark tasks, positive ints."""
        bad = {task: n for task, n in getattr(self, field) if task not in TASKS or not (isinstance(n, int) and n > 0)}
        if bad:
            raise ValueError(f"Budget {self.name!r}: {field} must name benchmark tasks with a positive "
                             f"number of {unit}, got {bad}")

    def dagger_iterations_for(self, task: str) -> int:
        return self.dagger_iterations if task in DAGGER_TASKS else 0

    def demos_for(self, task: str) -> int:
        return dict(self.task_demos).get(task, self.demos)

    def q1_episodes_for(self, task: str) -> int:
        return dict(self.task_q1_episodes).get(task, self.q1_episodes)

    def steps_for(self, task: str) -> int:
        return dict(self.task_train_steps).get(task, self.train_steps)

    def restart_steps_for(self, task: str) -> int:
        return dict(self.task_restart_steps).get(task, 0)

    def save_freq_for(self, task: str, steps: int | None = None) -> int:
        """`lerobot-train`'s `--save_freq` for `task`'s training (or one of `steps`): the smallest multiple
        of `save_freq` that saves at most `max_checkpoints` times, and never more rarely than once, at the end."""
        steps = self.steps_for(task) if steps is None else steps
        per_checkpoint = math.ceil(steps / self.max_checkpoints)
        return min(steps, self.save_freq * math.ceil(per_checkpoint / self.save_freq))


BUDGETS = {
    # ~10 minutes for all six tasks on 2 CPU cores: checks the pipeline, not the policy.
    "smoke": Budget("smoke", demos=4, train_steps=40, batch_size=16,
                    q1_episodes=2, q2_users=1, language_episodes=2, episode_length=40, save_freq=40,
                    force_fit_steps=20, step_fit_rollouts=2, step_fit_steps=20, dagger_iterations=1,
                    dagger_rollouts=2, task_restart_steps=((PUSHT, 20),)),
    # The docs' table. Training ran at 2-3 steps/s on 2 CPU cores with two loader workers under LeRobot
    # 0.6 (run H; its per-item loading dominated) and about 5.5 under 0.7 (run AD), so the whole suite
    # does not fit one working session. The docs' figures come from bases trained with these entries:
    # MedicineHandover's in run C, BedBathing's (4,000 steps, chosen on validation episodes) in run E,
    # ShelfCleaning's and Serving's in run H, DrinkFetching's (12,000 steps; 8,000 in runs I-AD) in
    # run AE, PushT's (400 demonstrations, 24,000 steps; 100 and 8,000 in runs D-AC) in run AD. From run AK
    # PushT's base is that one's DAgger base (160 labelled rollouts, 24,000 steps from scratch on the
    # aggregate, run AH) trained 24,000 steps more (run AJ): about 6 h of training here.
    # The weak bases (BedBathing, MedicineHandover, DrinkFetching: 1,400-2,400 frames from 60 demos)
    # get 200 demos. Q1 has 50 episodes (20 before run Z): at 20 a success rate's standard error is up
    # to 0.11 and a paired difference's up to about 0.15 (BedBathing), so "at least DP's success" could
    # not be told from one episode's luck (docs, run Z). Seeds 1000-1049 hold the earlier runs' 1000-1019.
    # The caregiving tasks' Q1 has 200 (run AQ): at 50 a paired success difference's standard error was
    # 0.05-0.09 and BedBathing's verdict turned on two episodes, and their 1,400 episodes take 5-46 min
    # here, where PushT's 350 take about 70 (12 s each). Seeds 1000-1199 hold the 1000-1049 of before.
    # Q2 has 24 users (6 before run AO): with 6 a trials 2-3 rate's standard error was about 0.12 and a
    # verdict turned on one or two users (ShelfCleaning, docs' run AN). Seeds 2000-2023 hold the earlier 2000-2005.
    "full": Budget("full", demos=60, train_steps=2500, batch_size=64,
                   q1_episodes=50, q2_users=24, language_episodes=12, episode_length=None, save_freq=500, num_workers=2,
                   task_q1_episodes=tuple((task, 200) for task in CAREGIVING_TASKS),
                   force_fit_steps=20_000, step_fit_rollouts=80, step_fit_steps=10_000, base_success=0.5,
                   dagger_iterations=1, dagger_rollouts=160, task_restart_steps=((PUSHT, 24_000),),
                   task_demos=((PUSHT, 400), ("BedBathing-v0", 200), ("MedicineHandover-v0", 200),
                               ("DrinkFetching-v0", 200)),
                   task_train_steps=((PUSHT, 24_000), ("BedBathing-v0", 4000), ("ShelfCleaning-v0", 2000),
                                     ("Serving-v0", 2500), ("MedicineHandover-v0", 5000),
                                     ("DrinkFetching-v0", 12_000))),
}


def task_slug(task: str) -> str:
    return task.removesuffix("-v0")


def env_type(task: str) -> str:
    return PUSHT if task == PUSHT else "caregiving"


def env_flags(task: str) -> list[str]:
    """`--env.*` flags of the recorder / lerobot-train for `task` (state observations)."""
    if task == PUSHT:
        return [f"--env.type={PUSHT}", "--env.obs_type=environment_state_agent_pos"]
    return ["--env.type=caregiving", f"--env.task={task}", "--env.obs_type=environment_state_agent_pos"]


def make_env_config(task: str, **overrides):
    """The LeRobot env config of `task` (state observations), with `overrides` (e.g. a schedule)."""
    if task == PUSHT:
        from gym_pusht_constrained.env_config import PushtConstrainedEnvConfig

        return PushtConstrainedEnvConfig(obs_type="environment_state_agent_pos", **overrides)
    if task not in CAREGIVING_TASKS:
        raise ValueError(f"Unknown benchmark task {task!r}; choose from {', '.join(TASKS)}")
    from gym_caregiving.env_config import CaregivingEnvConfig

    return CaregivingEnvConfig(task=task, obs_type="environment_state_agent_pos", **overrides)


def parse_tasks(value: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    names = [t.strip() for t in (value.split(",") if isinstance(value, str) else value) if t.strip()]
    if names == ["all"]:
        return TASKS
    by_slug = {task_slug(t).lower(): t for t in TASKS}
    out = []
    for name in names:
        task = name if name in TASKS else by_slug.get(name.lower())
        if task is None:
            raise ValueError(f"Unknown benchmark task {name!r}; choose from {', '.join(TASKS)} (or 'all')")
        out.append(task)
    if not out:
        raise ValueError("`tasks` is empty")
    return tuple(dict.fromkeys(out))


def parse_modes(value: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    names = [m.strip() for m in (value.split(",") if isinstance(value, str) else value) if m.strip()]
    if names == ["all"]:
        return MODES
    bad = [m for m in names if m not in MODES]
    if bad or not names:
        raise ValueError(f"Unknown sampler mode(s) {bad or names}; choose from {', '.join(MODES)} (or 'all')")
    return tuple(dict.fromkeys(names))
