"""Batch and dataset keys the project adds to LeRobot's (`lerobot.utils.constants`)."""

OBS_FORCE = "observation.force"  # measured contact-force magnitude, read by the force models and replanning
OBS_PREFERENCE = "observation.preference"  # a user's preference as a vector (preference_codecs.py)

# Per-frame labels a recording writes beside the observations (recording.py), read when building PrefMem.
ANNOTATION_CAREFUL = "annotation.careful"
ANNOTATION_PREFERENCE = "annotation.preference"
ANNOTATION_EXECUTED = "annotation.executed_action"
