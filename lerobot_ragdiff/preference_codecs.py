"""Decoders of the environments' explicit preference channel (`observation.preference`) into `Preference`.

Each environment documents its fixed-size vector (envs/gym_pusht_constrained/users.py,
envs/gym_caregiving/preferences.py); index 0 is always the "stated" flag. A decoder returns None when
nothing is stated.
"""

from collections.abc import Callable

import numpy as np

from .preferences import Preference, Region

PUSHT_HEADER, PUSHT_SLOT = 4, 7
CAREGIVING_DIM = 15


def decode_pusht_constrained(vec: np.ndarray) -> Preference | None:
    if vec[0] < 0.5:
        return None
    threshold = float(vec[2]) if vec[1] >= 0.5 else None
    regions = []
    for i in range(int(round(float(vec[3])))):
        s = vec[PUSHT_HEADER + i * PUSHT_SLOT: PUSHT_HEADER + (i + 1) * PUSHT_SLOT]
        if s[0] < 0.5:
            continue
        center = (float(s[2]), float(s[3]))
        if int(round(float(s[1]))) == 1:
            regions.append(Region("circle", center=center, radius=float(s[4])))
        elif int(round(float(s[1]))) == 2:
            regions.append(Region("box", center=center, half_extents=(float(s[4]), float(s[5])), angle=float(s[6])))
        else:
            raise ValueError(f"Unknown region shape code {s[1]} in a pusht_constrained preference vector")
    return Preference(force_threshold=threshold, regions=tuple(regions))


def decode_caregiving(vec: np.ndarray) -> Preference | None:
    if vec[0] < 0.5:
        return None
    threshold = float(vec[1]) if vec[1] > 0 else None
    kind = int(round(float(vec[2])))
    a, b, radius = tuple(map(float, vec[3:6])), tuple(map(float, vec[6:9])), float(vec[9])
    regions = ()
    if kind == 1:
        regions = (Region("sphere", center=a, radius=radius),)
    elif kind == 2:
        regions = (Region("capsule", start=a, end=b, radius=radius),)
    elif kind == 3:
        regions = (Region("box", center=a, half_extents=b),)
    elif kind != 0:
        raise ValueError(f"Unknown region kind code {kind} in a caregiving preference vector")
    goal = tuple(map(float, vec[10:13])) if any(vec[10:13]) else None
    choice = int(round(float(vec[14]))) if vec[14] >= 0 else None
    return Preference(force_threshold=threshold, regions=regions, goal=goal, choice=choice)


CODECS: dict[str, Callable[[np.ndarray], Preference | None]] = {
    "pusht_constrained": decode_pusht_constrained,
    "caregiving": decode_caregiving,
}


def codec_for(name: str, dim: int) -> Callable[[np.ndarray], Preference | None]:
    """The decoder called `name`, or for "auto" the one whose layout has `dim` entries."""
    if name != "auto":
        if name not in CODECS:
            raise ValueError(f"Unknown preference codec {name!r}; expected 'auto' or one of {tuple(CODECS)}")
        return CODECS[name]
    if dim == CAREGIVING_DIM:
        return decode_caregiving
    if dim > PUSHT_HEADER and (dim - PUSHT_HEADER) % PUSHT_SLOT == 0:
        return decode_pusht_constrained
    raise ValueError(f"No preference codec matches a {dim}-dim preference vector; set guidance.preference_codec")


def decode_batch(vectors, name: str = "auto") -> list[Preference | None]:
    """(B, P) array or tensor -> one Preference (or None: nothing stated) per row."""
    arr = np.asarray(vectors.detach().cpu() if hasattr(vectors, "detach") else vectors, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None]
    if not np.all(np.isfinite(arr)):
        raise ValueError("observation.preference contains NaN or inf")
    decode = codec_for(name, arr.shape[-1])
    return [decode(row) for row in arr]

