"""Per-chunk latency of every sampler mode against `dp` on one checkpoint, and retrieval latency/recall
as PrefMem grows. Everything is measured side by side in one run.

    .venv/bin/python benchmarks/bench_latency.py [--d_model=128 --n_layers=4 --steps=10 --sizes="[1e3,1e4,1e5,1e6]"]

Part 1 builds a ragdiff policy (random weights: latency does not depend on training) with a force head
and a PrefMem, then times `predict_action_chunk` for each mode, for the optimised sampler (memory
keys/values cached per chunk, base and prompt passes batched) and for the unoptimised reference path.
Part 2 times retrieval on synthetic keys of the policy encoder's width, shaped like a memory's (each
episode's windows a smooth path on the unit sphere; queries = a stored key plus small noise, i.e. a
revisited context): exact search and FAISS HNSW, p50/p99 over single queries, recall@5 of FAISS against
exact, and bytes per entry.
"""

import dataclasses
import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_ragdiff.configuration_ragdiff import SAMPLERS, GuidanceConfig, RagDiffConfig
from lerobot_ragdiff.memory.index import ExactIndex, FaissIndex
from lerobot_ragdiff.memory.store import PrefMem
from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy
from lerobot_ragdiff.scripts import cli
from timing import median_ms

PROG = "bench_latency.py"

REGION = {"regions": [{"kind": "circle", "center": [250.0, 250.0], "radius": 60.0}], "force_threshold": 5.0}


def make_policy(args) -> RagDiffPolicy:
    feats = {"observation.state": (2,), "observation.environment_state": (16,), "observation.force": (1,)}
    inputs = {k: PolicyFeature(FeatureType.ENV if "environment" in k else FeatureType.STATE, s) for k, s in feats.items()}
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
    stats = {k: {"min": torch.zeros(f.shape), "max": torch.full(f.shape, 512.0), "mean": torch.full(f.shape, 256.0),
                 "std": torch.full(f.shape, 100.0)} for k, f in {**inputs, **outputs}.items()}
    config = RagDiffConfig(
        device="cpu", input_features=inputs, output_features=outputs, d_model=args.d_model, n_layers=args.n_layers,
        n_heads=4, dim_feedforward=4 * args.d_model, horizon=16, n_action_steps=8, n_obs_steps=2,
        num_inference_steps=args.steps, noise_scheduler_type=args.scheduler, pretrained_backbone_weights=None,
        guidance=GuidanceConfig(preference=REGION, train_constraint=REGION, value_schedule="constant"))
    return RagDiffPolicy(config, dataset_stats=stats).eval()


def attach_random_memory(policy, n: int = 2000) -> None:
    rng = np.random.default_rng(0)
    windows = {"observation.state": torch.from_numpy(rng.uniform(0, 512, (n, 2, 2)).astype(np.float32)),
               "observation.environment_state": torch.from_numpy(rng.uniform(0, 512, (n, 2, 16)).astype(np.float32))}
    from lerobot_ragdiff.memory.encoders import PolicyEncoder

    encoder = PolicyEncoder(policy.retrieval)
    snippets = {k: v.numpy() for k, v in windows.items()}
    snippets["action"] = rng.uniform(0, 512, (n, 16, 2)).astype(np.float32)
    memory = PrefMem(encoder.encode_windows(windows), snippets, [{"preference": REGION}] * n,
                     {"encoder": "policy", "encoder_fingerprint": encoder.fingerprint})
    policy.attach_memory(memory)


def time_chunks(policy, batch, repeats: int) -> float:
    return median_ms(lambda: policy.predict_action_chunk(batch), repeats)


def bench_sampler(args) -> dict:
    import lerobot_ragdiff.modeling_ragdiff as modeling
    from lerobot_ragdiff import sampling

    policy = make_policy(args)
    attach_random_memory(policy)
    batch = {"observation.state": torch.rand(args.batch, 2, 2) * 2 - 1,
             "observation.environment_state": torch.rand(args.batch, 2, 16) * 2 - 1}
    results = {mode: {"optimised_ms": [], "reference_ms": []} for mode in SAMPLERS}
    original = sampling.sample_actions
    # Interleaved rounds (every mode, both paths, in turn) so that drifts of the shared machine hit all
    # cells alike; the figure of a cell is its median over rounds.
    for _ in range(args.rounds):
        for mode in SAMPLERS:
            policy.config.sampler = mode
            for reference in (False, True):
                modeling.sample_actions = lambda *a, _ref=reference, **k: original(*a, reference=_ref, **k)
                with torch.inference_mode():
                    results[mode]["reference_ms" if reference else "optimised_ms"].append(
                        time_chunks(policy, batch, args.repeats))
    modeling.sample_actions = original
    results = {m: {k: float(np.median(v)) for k, v in r.items()} for m, r in results.items()}
    dp = results["dp"]["optimised_ms"]
    for mode, r in results.items():
        r["ratio_vs_dp"] = r["optimised_ms"] / dp
        r["reference_ratio_vs_dp"] = r["reference_ms"] / dp
    return results


def trajectory_keys(rng, size: int, dim: int, episode_len: int) -> np.ndarray:
    """Synthetic memory keys shaped like real ones: windows of one episode are a smooth path (a random
    walk) on the unit sphere, episodes start at random points."""
    n_ep = -(-size // episode_len)
    starts = rng.standard_normal((n_ep, 1, dim), dtype=np.float32)
    steps = rng.standard_normal((n_ep, episode_len, dim), dtype=np.float32) * (0.6 / np.sqrt(dim))
    keys = (starts + np.cumsum(steps, axis=1)).reshape(-1, dim)[:size]
    return keys / np.linalg.norm(keys, axis=1, keepdims=True)


def bench_retrieval(args, dim: int) -> dict:
    rng = np.random.default_rng(0)
    out = {}
    for size in [int(s) for s in args.sizes]:
        data = trajectory_keys(rng, size, dim, args.episode_len)
        # Queries near stored entries, as retrieval sees them: a revisited context plus noise of norm
        # `query_noise` (uniformly random unit vectors are the hardest case for any ANN index).
        noise = rng.standard_normal((args.queries, dim), dtype=np.float32)
        noise *= args.query_noise / np.linalg.norm(noise, axis=1, keepdims=True)
        queries = data[rng.choice(size, args.queries)] + noise
        queries /= np.linalg.norm(queries, axis=1, keepdims=True)
        row = {}
        exact = ExactIndex(dim)
        exact.add(data)
        truth = exact.search(queries, 5)[1]
        for name, index in (("exact", exact), ("faiss_hnsw", None)):
            if index is None:
                start = time.perf_counter()
                index = FaissIndex(dim)
                index.add(data[: size - size // 100])  # the memory as loaded...
                for i in range(size - size // 100, size):  # ...then 1 % appended one by one at run time
                    index.add(data[i : i + 1])
                row["faiss_build_s"] = time.perf_counter() - start
            lat = []
            found = []
            for q in queries:
                start = time.perf_counter()
                _, idx = index.search(q[None], 5)
                lat.append(1000 * (time.perf_counter() - start))
                found.append(idx[0])
            row[name] = {"p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
                         "recall_at_5": float(np.mean([len(set(f) & set(t)) / 5 for f, t in zip(found, truth, strict=True)]))}
        import faiss

        row["bytes_per_entry"] = {"exact": dim * 4,
                                  "faiss_hnsw": round(faiss.serialize_index(index._index).nbytes / size, 1)}
        out[size] = row
        print(f"retrieval {size:>8}: exact p50 {row['exact']['p50_ms']:.3f} ms, faiss p50 {row['faiss_hnsw']['p50_ms']:.3f} ms "
              f"p99 {row['faiss_hnsw']['p99_ms']:.3f} ms recall@5 {row['faiss_hnsw']['recall_at_5']:.3f}", flush=True)
        del data, exact, index
    return out


@dataclasses.dataclass
class BenchLatencyConfig:
    d_model: int = 128
    n_layers: int = 4
    steps: int = 10
    # DDPM or DDIM.
    scheduler: str = "DDIM"
    batch: int = 1
    repeats: int = 5
    rounds: int = 5
    # Torch threads (1: reproducible per-chunk latency).
    threads: int = 1
    # Memory sizes the retrieval is timed at.
    sizes: list[float] = dataclasses.field(default_factory=lambda: [1e3, 1e4, 1e5, 1e6])
    queries: int = 500
    # Norm of the noise added to stored keys.
    query_noise: float = 0.05
    # Entries per synthetic episode.
    episode_len: int = 100
    skip_retrieval: bool = False
    skip_sampler: bool = False
    # A JSON file for the figures (overwritten).
    output: str = "outputs/bench/latency.json"

    def __post_init__(self):
        if self.scheduler not in ("DDPM", "DDIM"):
            raise ValueError(f"`--scheduler` must be DDPM or DDIM. Got {self.scheduler!r}.")


def main(argv: list[str] | None = None):
    args = cli.parse(BenchLatencyConfig, cli.argv(argv), PROG, cli.RENAMED_FLAGS | {"--out": "--output"})
    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    report = {"date": date.today().isoformat(), "machine": f"{platform.machine()}, {torch.get_num_threads()} torch threads",
              "args": dataclasses.asdict(args)}
    if not args.skip_sampler:
        report["sampler"] = bench_sampler(args)
        print("| mode | optimised ms/chunk | × dp | naive reference ms/chunk | × dp |\n|---|---|---|---|---|")
    for mode, r in report.get("sampler", {}).items():
        print(f"| {mode} | {r['optimised_ms']:.1f} | {r['ratio_vs_dp']:.2f} | {r['reference_ms']:.1f} | "
              f"{r['reference_ratio_vs_dp']:.2f} |")
    if not args.skip_retrieval:
        report["retrieval"] = bench_retrieval(args, args.d_model)
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
