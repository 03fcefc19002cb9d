import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.abspath(os.environ.get("EMBRL_SHARED") or os.path.join(ROOT, "..", "shared"))  # a worktree sits elsewhere
CONFIGS = os.path.join(ROOT, "configs")
SUBSET_TRAIN = os.path.join(ROOT, "data", "alfred", "alfred_subset_train.jsonl")
SUBSET_VALID = os.path.join(ROOT, "data", "alfred", "alfred_subset_valid_seen.jsonl")

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("DS_ACCELERATOR", "cpu")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


def shared_path(*parts):
    return os.path.join(SHARED, *parts)
