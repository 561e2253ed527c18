"""`lerobot-ragdiff-memory {build,inspect,update,push,pull}`: manage a PrefMem.

    lerobot-ragdiff-memory build --policy.path=CKPT --dataset.repo_id=R --dataset.root=D --out=MEM [--stride=4]
        [--memory.encoder=policy|clip|siglip --memory.encoder_name=ID_OR_PATH --memory.text_encoder=ID|minilm]
    lerobot-ragdiff-memory inspect --path=MEM
    lerobot-ragdiff-memory update --path=MEM --entry=3,7 --preference='{"force_threshold": 5}'
    lerobot-ragdiff-memory push --path=MEM --repo_id=user/my_prefmem
    lerobot-ragdiff-memory pull --repo_id=user/my_prefmem [--revision=main]
"""

import argparse
import json
import sys
from collections import Counter

import numpy as np


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lerobot-ragdiff-memory", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="build a memory from LeRobotDataset episodes")
    b.add_argument("--policy.path", dest="policy_path", required=True)
    b.add_argument("--dataset.repo_id", dest="repo_id", required=True)
    b.add_argument("--dataset.root", dest="root", required=True)
    b.add_argument("--out", required=True)
    b.add_argument("--stride", type=int, default=4)
    b.add_argument("--episodes", default=None, help="comma-separated episode indices (default: all)")
    b.add_argument("--memory.encoder", dest="encoder", default=None)
    b.add_argument("--memory.encoder_name", dest="encoder_name", default=None)
    b.add_argument("--memory.text_encoder", dest="text_encoder", default=None)
    b.add_argument("--memory.index", dest="index", default=None)
    b.add_argument("--preference_codec", default="auto")
    b.add_argument("--preference_key", default=None,
                   help="column of the preference vectors (default: annotation.preference, else observation.preference)")
    b.add_argument("--only_careful", action="store_true", help="keep only demonstrations that respected their user")
    b.add_argument("--no_copy_dataset", action="store_true", help="do not copy the dataset into the memory")
    i = sub.add_parser("inspect", help="summarise a memory")
    i.add_argument("--path", required=True)
    u = sub.add_parser("update", help="overwrite the preference of given entries")
    u.add_argument("--path", required=True)
    u.add_argument("--entry", required=True, help="comma-separated entry indices")
    u.add_argument("--preference", required=True, help="a preference as JSON")
    p = sub.add_parser("push", help="upload a memory as a Hub dataset repo")
    p.add_argument("--path", required=True)
    p.add_argument("--repo_id", required=True)
    p.add_argument("--private", action="store_true")
    g = sub.add_parser("pull", help="download a memory from the Hub and print its local path")
    g.add_argument("--repo_id", required=True)
    g.add_argument("--revision", default=None)
    return parser


def cmd_build(args) -> None:
    from lerobot_ragdiff.memory.build import build_memory
    from lerobot_ragdiff.modeling_ragdiff import RagDiffPolicy

    policy = RagDiffPolicy.from_pretrained(args.policy_path).eval()
    for name in ("encoder", "encoder_name", "text_encoder", "index"):
        if getattr(args, name) is not None:
            setattr(policy.config.memory, name, getattr(args, name))
    policy.config.memory.validate()
    episodes = [int(e) for e in args.episodes.split(",")] if args.episodes else None
    memory = build_memory(policy, args.root, args.repo_id, args.out, stride=args.stride, episodes=episodes,
                          copy_dataset=not args.no_copy_dataset, preference_codec=args.preference_codec,
                          preference_key=args.preference_key, only_careful=args.only_careful)
    print(f"Built a memory of {len(memory)} entries (encoder {memory.manifest['encoder']}, dim {memory.dim}) "
          f"at {args.out}")


def summary(memory) -> dict:
    kinds = Counter()
    thresholds = []
    for pref in memory.preferences:
        kinds.update(r.kind for r in pref.regions)
        if pref.force_threshold is not None:
            thresholds.append(pref.force_threshold)
    nearest = nearest_similarities(memory)
    return {
        "entries": len(memory), "dim": memory.dim, "index": memory.index_kind,
        "encoder": memory.manifest.get("encoder"), "dataset": memory.manifest.get("dataset_repo_id"),
        "runtime_entries": sum(e.get("source") == "runtime" for e in memory.entries),
        "updated_entries": sum(bool(e.get("updated")) for e in memory.entries),
        "with_force_threshold": len(thresholds),
        "force_threshold_range": [min(thresholds), max(thresholds)] if thresholds else None,
        "region_kinds": dict(kinds),
        "instructions": sorted({e.get("instruction") for e in memory.entries if e.get("instruction")})[:10],
        # Similarity of entries to their nearest other entry of the same demonstration (in-cluster) and
        # of another one (out-of-cluster): choose memory.delta in the gap, as the paper does.
        **{f"nearest_{name}_similarity_quantiles": {
            q: round(float(np.quantile(values, q)), 4) for q in (0.05, 0.25, 0.5, 0.75, 0.95)}
           for name, values in nearest.items() if len(values)},
    }


def nearest_similarities(memory, sample: int = 256) -> dict[str, np.ndarray]:
    """For up to `sample` entries: the similarity to their nearest other entry of the same episode and
    of another episode (entries appended at run time count as one episode of their own)."""
    rows = np.random.default_rng(0).choice(len(memory), min(len(memory), sample), replace=False)
    episodes = np.array([e.get("episode_index", -1) for e in memory.entries])
    best = {"in_episode": np.full(len(rows), -np.inf), "other_episode": np.full(len(rows), -np.inf)}
    for start in range(0, len(memory), 65_536):  # blocks of entries: bounded memory for large banks
        cols = np.arange(start, min(start + 65_536, len(memory)))
        scores = memory.embeddings[rows] @ memory.embeddings[cols].T
        scores[rows[:, None] == cols[None]] = -np.inf  # not itself
        same = episodes[rows][:, None] == episodes[cols][None]
        for name, mask in (("in_episode", same), ("other_episode", ~same)):
            best[name] = np.maximum(best[name], np.where(mask, scores, -np.inf).max(1))
    return {name: values[np.isfinite(values)] for name, values in best.items()}


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    from lerobot_ragdiff.memory.store import PrefMemError, PrefMem
    from lerobot_ragdiff.preferences import Preference

    try:
        if args.command == "build":
            cmd_build(args)
        elif args.command == "inspect":
            print(json.dumps(summary(PrefMem.load(args.path)), indent=2))
        elif args.command == "update":
            memory = PrefMem.load(args.path)
            preference = Preference.from_json(args.preference)
            indices = [int(e) for e in args.entry.split(",")]
            for i in indices:
                if not 0 <= i < len(memory):
                    raise PrefMemError(f"Entry {i} does not exist (the memory has {len(memory)} entries)")
            for i in indices:
                memory.preferences[i] = memory.preferences[i].merged_with(preference)
                memory.entries[i]["preference"] = memory.preferences[i].to_dict()
                memory.entries[i]["updated"] = True
            memory.save()
            print(f"Updated entries {indices}")
        elif args.command == "push":
            print(PrefMem.load(args.path).push_to_hub(args.repo_id, private=args.private or None))
        elif args.command == "pull":
            from huggingface_hub import snapshot_download
            from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

            try:
                folder = snapshot_download(repo_id=args.repo_id, repo_type="dataset", revision=args.revision)
            except (HfHubHTTPError, LocalEntryNotFoundError) as err:  # not on the Hub, or offline and not cached
                raise PrefMemError(f"Cannot fetch the dataset repo {args.repo_id!r}"
                                   f"{f' at {args.revision!r}' if args.revision else ''}: {err}") from err
            PrefMem.load(folder)  # validate what was downloaded
            print(folder)
    except (PrefMemError, ValueError, FileExistsError) as err:
        sys.exit(f"lerobot-ragdiff-memory {args.command}: error: {err}")


if __name__ == "__main__":
    main()
