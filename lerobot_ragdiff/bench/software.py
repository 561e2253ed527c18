"""What software and machine computed a benchmark cell: the versions its figures may depend on (the
physics engines, the learning stack), recorded beside the figures so that a table read later, or on
another machine, says what produced it."""

from __future__ import annotations

import copy
import functools
import os
import platform
from importlib import metadata

# The distributions whose versions can move a cell's figures: physics (mujoco, pymunk), the policy and
# its training (torch, lerobot, diffusers, transformers), the envs' API and the numerics under them.
PACKAGES = ("torch", "lerobot", "diffusers", "transformers", "mujoco", "pymunk", "gymnasium", "numpy",
            "faiss-cpu", "lerobot_policy_ragdiff")


def software_versions() -> dict:
    """{"python": ..., "machine": ..., "cpus": ..., "packages": {name: version or None}} of this process
    (a copy: a caller may change it)."""
    return copy.deepcopy(_software_versions())


@functools.lru_cache(maxsize=1)
def _software_versions() -> dict:
    packages = {}
    for name in PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {"python": platform.python_version(), "machine": f"{platform.machine()}, {platform.system()}",
            "cpus": os.cpu_count(), "packages": packages}


def describe(software: dict) -> str:
    """One line: 'Python 3.12.1 on x86_64, Linux (2 CPUs); torch 2.11.0, lerobot 0.7.1, ...'."""
    packages = ", ".join(f"{name} {version}" for name, version in software["packages"].items() if version)
    return f"Python {software['python']} on {software['machine']} ({software['cpus']} CPUs); {packages}"


def software_lines(cells: list[dict]) -> list[str]:
    """The report's lines on what computed `cells`: each distinct software record with its cells' count,
    and how many cells predate the record."""
    groups: dict[str, int] = {}
    unrecorded = 0
    for cell in cells:
        if "software" not in cell:
            unrecorded += 1
            continue
        line = describe(cell["software"])
        groups[line] = groups.get(line, 0) + 1
    lines = [f"- {count} cell(s): {line}" for line, count in groups.items()]
    if unrecorded:
        lines.append(f"- {unrecorded} cell(s) record no software (computed before cells recorded it)")
    return lines
