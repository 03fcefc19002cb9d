"""Every token length a run is given fits the policy's context window: checked before anything starts, so a length
such as 10**20 never reaches an allocator (a KV cache, a padded batch) and a prompt plus its response always fits."""

from __future__ import annotations

import json
import os
from typing import Any, Optional

from embrl.errors import ConfigError


def context_length(cfg: Any) -> Optional[int]:
    """The policy's max_position_embeddings: from model.path's config.json, or the tiny model a preset builds there;
    None when neither is known yet (a missing path is reported by the code that loads it)."""
    conf_path = os.path.join(cfg.model.path, "config.json")
    if os.path.isfile(conf_path):
        try:
            with open(conf_path) as f:
                conf = json.load(f)
        except (OSError, ValueError) as e:
            raise ConfigError(f"'model.path' {cfg.model.path}: config.json is unreadable ({e})") from None
        n = conf.get("max_position_embeddings") or (conf.get("text_config") or {}).get("max_position_embeddings")
        return int(n) if isinstance(n, int) and not isinstance(n, bool) and n > 0 else None
    if cfg.model.build_tiny_if_missing:
        return cfg.model.tiny.max_position_embeddings
    return None


def check_inputs(cfg: Any) -> None:
    n = context_length(cfg)
    if n is None:
        return
    prompt, gen = cfg.data.prompt_max_len, cfg.rollout.generate_max_len
    if prompt + gen > n:
        raise ConfigError(f"'data.prompt_max_len' ({prompt}) + 'rollout.generate_max_len' ({gen}) = {prompt + gen} tokens exceed "
                          f"the context of the model at 'model.path' ({n} positions): lower one of them")
    if cfg.rollout.max_model_len is not None and cfg.rollout.max_model_len > n:
        raise ConfigError(f"'rollout.max_model_len' ({cfg.rollout.max_model_len}) exceeds the context of the model at 'model.path' "
                          f"({n} positions)")
