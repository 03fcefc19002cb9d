"""EmbodiedBench's episode limits, shared by every domain (EB-ALFRED and EB-Habitat use the same numbers)."""

MAX_ENV_STEPS = 30
MAX_INVALID_ACTIONS = 10
