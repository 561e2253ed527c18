"""The five caregiving tasks, by family: the cleaning tasks (``wiping.py``: bed bathing, shelf
cleaning) and the delivery tasks (``delivery.py``: medicine handover, serving, drink fetching). The gym
ids' entry points name this module. See ``docs/caregiving.md`` for the scenes, users, metrics and what
is simplified.
"""

from .delivery import DRINKS, INSTRUCTIONS, DrinkFetchingEnv, MedicineHandoverEnv, ServingEnv
from .wiping import CLEAN_FORCE, PAINT_RGBA, STAIN_RGBA, WIPE_RADIUS, BedBathingEnv, ShelfCleaningEnv, WipeTracker

__all__ = [
    "BedBathingEnv", "CLEAN_FORCE", "DRINKS", "DrinkFetchingEnv", "INSTRUCTIONS", "MedicineHandoverEnv",
    "PAINT_RGBA", "STAIN_RGBA", "ServingEnv", "ShelfCleaningEnv", "WIPE_RADIUS", "WipeTracker",
]
