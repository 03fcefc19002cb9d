"""What an RFT run needs on disk before any actor starts: the policy directory and the per-step RFT dataset."""

from __future__ import annotations

import os
from typing import Any


def prepare_inputs(cfg: Any) -> str:
    """The policy directory (a tiny model built where the preset allows) and the RFT dataset (built when missing and
    data.build_if_missing); returns the model's path."""
    from embrl.data.rft_dataset import build_rft_dataset
    from embrl.models.tiny import ensure_model

    model_path = ensure_model(cfg)
    if cfg.reward.mode == "offline" and not os.path.isdir(os.path.join(cfg.data.dataset_dir, "hf")):
        if not cfg.data.build_if_missing:
            raise FileNotFoundError(f"'data.dataset_dir' {cfg.data.dataset_dir} holds no dataset; run `embrl data alfred` or set data.build_if_missing=true")
        build_rft_dataset(cfg.data.src, cfg.data.dataset_dir, cfg, tokenizer_path=model_path, progress=False)
    return model_path
