"""The memory's one error type: what a CLI catches to print a one-line error."""


class PrefMemError(ValueError):
    """A memory that cannot be used: corrupt, malformed, mismatched with the policy, or missing."""
