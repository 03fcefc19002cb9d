"""The files each command reads, checked before anything starts. The config's own checks read no file (embrl/config);
each module below has a `check_inputs(cfg)` beside the code that reads the files, raising ConfigError naming the key,
so the CLI exits 2 before any actor starts. A module is imported only when its command runs."""

from __future__ import annotations

import importlib
from typing import Any

# a training run builds its RFT dataset when missing and, with reward.mode=online, plays episodes of online.src;
# the repro trains SFT rows and RFT runs on top of its own inputs
_TRAIN = ("embrl.reward", "embrl.data.rft_dataset", "embrl.online", "embrl.models.context")
CHECKS = {
    "train": _TRAIN,
    "score": ("embrl.reward",),
    "data alfred": ("embrl.data.rft_dataset",),
    "data sft-expert": ("embrl.data.sft_expert",),
    "eval": ("embrl.evaluation.runner",),
    "repro": ("launch.repro_config", "embrl.data.sft_expert", *_TRAIN),
}


def check_inputs(cfg: Any, command: str) -> None:
    """The files `command` ("train", "score", "data alfred", "data sft-expert", "eval", "repro") reads."""
    for module in CHECKS[command]:
        importlib.import_module(module).check_inputs(cfg)
