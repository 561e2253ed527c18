"""Render the pictures of docs/caregiving.md: one PNG per task (the scene camera with the user's region
in red and goal in green, next to the wrist camera and the two 96x96 observation images), taken part
way through a careful expert's episode.

    .venv/bin/python -m gym_caregiving.render_docs --output_dir=docs/img
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import draccus
import gymnasium as gym
import imageio.v2 as imageio
import numpy as np

from . import TASKS, make_expert

# (seed, steps into the careful expert's episode) of each picture
SHOTS = {
    "BedBathing-v0": (1, 24),
    "MedicineHandover-v0": (1, 13),
    "Serving-v0": (2, 9),
    "ShelfCleaning-v0": (0, 30),
    "DrinkFetching-v0": (1, 26),
}


def render_task(task: str, seed: int, steps: int) -> np.ndarray:
    env = gym.make(f"gym_caregiving/{task}", obs_type="pixels_agent_pos", disable_env_checker=True)
    obs, info = env.reset(seed=seed)
    expert = make_expert(env, careful=True, rng=np.random.default_rng(seed))
    expert.reset(obs, info)
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(expert.act(obs, info))
        if term or trunc:
            break
    e = env.unwrapped
    scene = e.render_camera("scene", 640, 480, high_quality=True, show_regions=True)
    wrist = e.render_camera("wrist", 240, 240, high_quality=True)
    side = np.full((480, 240, 3), 255, dtype=np.uint8)
    side[:240] = wrist  # the wrist camera, full size
    side[260:356, 16:112] = obs["pixels"]["scene"]  # what the policy sees: 96 x 96 scene and wrist
    side[260:356, 128:224] = obs["pixels"]["wrist"]
    env.close()
    return np.concatenate([scene, side], axis=1)


@dataclass
class RenderDocsConfig:
    # Folder the PNGs are written to.
    output_dir: str = "docs/img"


def main(argv: list[str] | None = None):
    args = sys.argv[1:] if argv is None else argv
    if any(arg.split("=")[0] == "--out" for arg in args):
        sys.exit("render_docs: error: `--out` is now `--output_dir`")
    out = Path(draccus.parse(RenderDocsConfig, args=args).output_dir)
    out.mkdir(parents=True, exist_ok=True)
    for task in TASKS:
        seed, steps = SHOTS[task]
        path = out / f"caregiving_{task.split('-')[0].lower()}.png"
        imageio.imwrite(path, render_task(task, seed, steps))
        print(path)


if __name__ == "__main__":
    main()
