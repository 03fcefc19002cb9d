"""Freezing the vision tower / projector by module, whatever the transformers version names the parameters."""

from __future__ import annotations

from typing import List, Optional, Tuple

import torch


def find_vision_modules(model: torch.nn.Module) -> Tuple[Optional[torch.nn.Module], Optional[torch.nn.Module]]:
    """(vision tower, projector): the module that holds patch_embed and a merger, and that merger."""
    for _, module in model.named_modules():
        if hasattr(module, "patch_embed") and hasattr(module, "merger"):
            return module, module.merger
    return None, None


def apply_freezing(model: torch.nn.Module, vision: bool, projector: bool, language: bool = False) -> List[str]:
    """Sets requires_grad; returns the names of frozen parameters."""
    tower, merger = find_vision_modules(model)
    frozen_ids = set()
    if tower is not None and vision:
        merger_ids = {id(p) for p in merger.parameters()} if merger is not None else set()
        frozen_ids |= {id(p) for p in tower.parameters() if id(p) not in merger_ids}
    if merger is not None and projector:
        frozen_ids |= {id(p) for p in merger.parameters()}
    if language:
        tower_ids = {id(p) for p in tower.parameters()} if tower is not None else set()
        frozen_ids |= {id(p) for p in model.parameters() if id(p) not in tower_ids}
    names = []
    for name, p in model.named_parameters():
        if id(p) in frozen_ids:
            p.requires_grad_(False)
            names.append(name)
    return names
