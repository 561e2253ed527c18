"""How good a checkpoint's force model g_phi is, used as value guidance uses it.

At every frame t of a dataset's demonstrations, the next `horizon` demonstrated actions are scored as
one chunk, from frame t's state (`ForceModels.chunk_force`, the value functions' own call), and each
step's prediction is compared with the force measured after it. Prints, per checkpoint: the
correlation (all steps, and steps in contact), the mean absolute error in and out of contact, and
the slope of the predicted force in the commanded height (N per mm, in contact): the quantity that
decides how far a gradient step on J_force moves the tool. Optionally draws predicted against
measured force per checkpoint.

    .venv/bin/python benchmarks/bench_force_model.py --dataset.root=outputs/bench_full/ShelfCleaning/dataset \
        --checkpoints="[outputs/bench_full/ShelfCleaning/train/checkpoints/last/pretrained_model,<another>]" \
        [--horizon=15] [--height_dim=2] [--plot=docs/img/force_model.png]

The pairs are the checkpoint's own training data unless `--dataset.root` names another recording.
"""

import os
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

import lerobot_policy_ragdiff  # noqa: E402,F401  (registers the policy type)
from lerobot_ragdiff.figures import pyplot, save_figure  # noqa: E402
from lerobot_ragdiff.scripts import cli  # noqa: E402
from lerobot_ragdiff.force_fit import load_columns  # noqa: E402
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE  # noqa: E402
from lerobot_ragdiff.keys import OBS_FORCE  # noqa: E402
from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy  # noqa: E402

CONTACT = 0.5  # N, as the caregiving envs' CONTACT_EPS


def chunk_pairs(episodes: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(frame t, frames t..t+H-1 of its chunk), clamped at each episode's last action."""
    starts, chunks = [], []
    for e in np.unique(episodes):
        idx = np.flatnonzero(episodes == e)
        last = idx[-2] if len(idx) > 1 else idx[-1]  # the last action with a force measured after it
        for t in idx[:-1]:
            starts.append(t)
            chunks.append(np.minimum(t + np.arange(horizon), last))
    return np.array(starts), np.array(chunks)


def evaluate(policy: RagDiffPolicy, cols: dict, horizon: int, height_dim: int) -> dict:
    forces = policy.forces
    if forces.force_head is None:
        raise SystemExit("This checkpoint has no force model (trained without `observation.force`).")
    stats = policy.stats
    as_t = lambda k: torch.tensor(cols[k], dtype=torch.float32)  # noqa: E731
    keys = (OBS_STATE, OBS_ENV_STATE) if policy.config.env_state_feature else (OBS_STATE,)
    state = forces.state_features({k: stats.normalize(as_t(k), k)[:, None] for k in keys})  # one step per frame
    actions = as_t("action")
    start, chunk = chunk_pairs(cols["episode_index"], horizon)
    x = stats.normalize(actions, "action")[torch.from_numpy(chunk)].requires_grad_(True)
    predicted = forces.chunk_force(state[torch.from_numpy(start)][:, None, :])(x)
    (grad,) = torch.autograd.grad(predicted.sum(), x)
    mm = torch.zeros(actions.shape[-1])
    mm[height_dim] = 1e-3
    per_mm = (stats.normalize(actions[:1] + mm, "action") - stats.normalize(actions[:1], "action"))[0, height_dim]
    pred = predicted.detach().numpy().ravel()
    measured = cols[OBS_FORCE].reshape(-1)[chunk + 1].ravel()
    slope = (grad[..., height_dim] * per_mm).numpy().ravel()
    c = measured > CONTACT
    return {"pred": pred, "measured": measured, "contact": c, "R": np.corrcoef(pred, measured)[0, 1],
            "R_contact": np.corrcoef(pred[c], measured[c])[0, 1], "mae_contact": np.abs(pred - measured)[c].mean(),
            "mae_free": np.abs(pred - measured)[~c].mean(), "mean_contact": measured[c].mean(),
            "slope": np.median(slope[c]), "slope_p10_p90": np.percentile(slope[c], [10, 90])}


PROG = "bench_force_model.py"


@dataclass
class BenchForceModelConfig:
    # `--dataset.root`: the recording whose frames the heads are scored on.
    dataset: cli.DatasetRootConfig = field(default_factory=cli.DatasetRootConfig)
    # The pretrained_model folders compared.
    checkpoints: list[str] = field(default_factory=list)
    # Chunk steps scored (the executed actions).
    horizon: int = 15
    # Action dimension of the commanded height.
    height_dim: int = 2
    plot: str | None = None

    def __post_init__(self):
        if self.dataset.root is None or not self.checkpoints:
            raise ValueError('`--dataset.root` and `--checkpoints="[CKPT,...]"` are required.')


def main(argv: list[str] | None = None) -> None:
    args = cli.parse(BenchForceModelConfig, cli.argv(argv), PROG)
    cols = load_columns(Path(args.dataset.root))
    results = []
    for path in args.checkpoints:
        policy = RagDiffPolicy.from_pretrained(path).eval()
        r = evaluate(policy, cols, args.horizon, args.height_dim)
        parts = Path(path).parts  # <run>/<task>/train/checkpoints/<step>/pretrained_model, or .../force_fit/...
        stage = next((i for i in range(len(parts) - 1, 1, -1) if parts[i] in ("train", "force_fit")), None)
        run = "/".join(parts[stage - 2:stage]) + (" (fitted)" if parts[stage] == "force_fit" else "") \
            if stage is not None else path
        r["name"] = f"{policy.config.force_model}: {run}"
        results.append(r)
        print(f"{r['name']}: {len(r['pred'])} chunk steps; R {r['R']:.2f}, in contact {r['R_contact']:.2f}; MAE in "
              f"contact {r['mae_contact']:.2f} N (measured mean {r['mean_contact']:.1f}), out of contact "
              f"{r['mae_free']:.2f} N; dF/d(commanded height) in contact, median {r['slope']:.3f} N/mm "
              f"(p10 {r['slope_p10_p90'][0]:.3f}, p90 {r['slope_p10_p90'][1]:.3f})")
    if args.plot:
        plt = pyplot()

        fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 4), squeeze=False)
        top = max(np.percentile(r["measured"], 99.5) for r in results)
        for ax, r in zip(axes[0], results):
            ax.hexbin(r["measured"], r["pred"], gridsize=40, extent=(0, top, 0, top), bins="log", cmap="viridis")
            ax.plot([0, top], [0, top], "w--", lw=1)
            ax.set(xlabel="measured force after the step [N]", ylabel="g_phi's prediction [N]",
                   title=f"{r['name']}\nR {r['R']:.2f} (contact {r['R_contact']:.2f}), "
                         f"slope {r['slope']:.3f} N/mm")
        print(f"wrote {save_figure(fig, Path(args.plot))}")


if __name__ == "__main__":
    main()
