"""The files each command reads, checked before anything starts. The config's own checks read no file (embrl/config);
each check here lives beside the code that reads the file and raises ConfigError naming its key, so the CLI exits 2
before any actor starts. Every check imports what it needs only when it runs."""

from __future__ import annotations

from typing import Any


def _reward(cfg: Any) -> None:
    from embrl.reward import check_inputs

    check_inputs(cfg)


def _rft_data(cfg: Any) -> None:
    from embrl.data.rft_dataset import check_inputs

    check_inputs(cfg)


def _sft_rows(cfg: Any) -> None:
    from embrl.data.sft_expert import check_inputs

    check_inputs(cfg)


def _online(cfg: Any) -> None:
    from embrl.online import check_inputs

    check_inputs(cfg)


def _eval(cfg: Any) -> None:
    from embrl.evaluation.runner import check_inputs

    check_inputs(cfg)


def _repro(cfg: Any) -> None:
    from launch.repro_config import check_inputs

    check_inputs(cfg)


# a training run builds its RFT dataset when missing and, with reward.mode=online, plays episodes of online.src;
# the repro trains SFT rows and RFT runs on top of its own inputs
_TRAIN = (_reward, _rft_data, _online)
CHECKS = {
    "train": _TRAIN,
    "score": (_reward,),
    "data alfred": (_rft_data,),
    "data sft-expert": (_sft_rows,),
    "eval": (_eval,),
    "repro": (_repro, _sft_rows, *_TRAIN),
}


def check_inputs(cfg: Any, command: str) -> None:
    """The files `command` ("train", "score", "data alfred", "data sft-expert", "eval", "repro") reads."""
    for check in CHECKS[command]:
        check(cfg)
