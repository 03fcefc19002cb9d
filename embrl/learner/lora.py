"""LoRA through peft as a learner option (`learner.lora_rank` > 0): the adapters are injected into the model in place
(it stays the transformers class, so the shared-prefix forward, DeepSpeed and `save_pretrained` see the same module),
only the adapters train, and everything that leaves the learner (weight sync, fingerprints, the HF checkpoint) is the
merged model under the base model's own parameter names: engines (hf, mock, vLLM) never know LoRA was used."""

from __future__ import annotations

import re
from typing import Any, Dict, Iterator, List, Optional, Sequence, Set, Tuple

import torch

INSTALL_HINT = "pip install 'peft==0.22.0' (or pip install -e '.[lora]', or `make setup`)"
ADAPTER = "default"


def _lora_layer_cls():
    try:
        from peft.tuners.lora import LoraLayer
    except ModuleNotFoundError as e:
        raise ModuleNotFoundError(f"'learner.lora_rank' > 0 needs the package 'peft'; install it: {INSTALL_HINT}") from e
    return LoraLayer


def decoder_layer_count(model: torch.nn.Module) -> int:
    """Blocks under a `.layers.N.` name (the decoder's in every supported model; a vision tower's are `blocks`)."""
    found = {int(m.group(1)) for n, _ in model.named_modules() for m in [re.search(r"(?:^|\.)layers\.(\d+)$", n)] if m}
    return max(found) + 1 if found else 0


def apply_lora(model: torch.nn.Module, rank: int, alpha: float, dropout: float, target_modules: Sequence[str],
               exclude_modules: Sequence[str] = (), top_layers: Optional[int] = None) -> List[str]:
    """Injects LoRA adapters into the modules whose names end with one of `target_modules` (outside
    `exclude_modules`, e.g. a frozen vision tower; within the top `top_layers` decoder layers when set) and freezes
    everything else; returns the adapted module names."""
    _lora_layer_cls()
    from peft import LoraConfig, inject_adapter_in_model

    layers = None
    if top_layers is not None:
        n = decoder_layer_count(model)
        if not 1 <= top_layers <= n:
            raise ValueError(f"'learner.lora_layers'={top_layers}: this model has {n} decoder layers (`.layers.N`), so it must be 1..{n}")
        layers = list(range(n - top_layers, n))
    cfg = LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=dropout, target_modules=list(target_modules),
                     exclude_modules=list(exclude_modules) or None, bias="none", layers_to_transform=layers,
                     layers_pattern="layers" if layers is not None else None)
    try:
        inject_adapter_in_model(cfg, model, adapter_name=ADAPTER)
    except ValueError as e:  # peft's "Target modules {...} not found in the base model"
        names = sorted({n.rsplit(".", 1)[-1] for n, m in model.named_modules() if isinstance(m, torch.nn.Linear)})
        raise ValueError(f"'learner.lora_target_modules' {list(target_modules)} matches no module of this model "
                         f"(its linear layers end in: {', '.join(names)}): {e}") from e
    for name, p in model.named_parameters():
        p.requires_grad_(".lora_" in name)  # peft does this too; stated here because the optimizer relies on it
    return adapted_modules(model)


def adapted_modules(model: torch.nn.Module) -> List[str]:
    LoraLayer = _lora_layer_cls()
    return [n for n, m in model.named_modules() if isinstance(m, LoraLayer)]


def has_lora(model: torch.nn.Module) -> bool:
    return any(".lora_" in n for n, _ in model.named_parameters())


def base_name(name: str) -> str:
    """peft moves an adapted module's weight under `base_layer`: the plain model's name for it."""
    return name.replace(".base_layer.", ".")


def _merge_plan(model: torch.nn.Module, changed_only: bool, only: Optional[Set[str]]) -> Iterator[Tuple[str, torch.Tensor, Any]]:
    """(plain name, parameter, its LoRA layer or None) of what `merged_params` yields, nothing computed; changed_only:
    every tensor of a layer with an adapted weight (`changed_layers`: vLLM loads only whole modules)."""
    from embrl.learner.buckets import changed_layers, layer_key

    LoraLayer = _lora_layer_cls()
    adapted: Dict[int, Any] = {}
    for _, m in model.named_modules():
        if isinstance(m, LoraLayer):
            adapted[id(m.get_base_layer().weight)] = m
    named = [(base_name(n), p) for n, p in model.named_parameters() if ".lora_" not in n]
    layers = changed_layers(n for n, p in named if id(p) in adapted)
    for name, p in named:
        if only is not None and name not in only:
            continue
        if not changed_only or layer_key(name) in layers:
            yield name, p, adapted.get(id(p))


def merged_params(model: torch.nn.Module, changed_only: bool, only: Optional[Set[str]] = None) -> Iterator[Tuple[str, torch.Tensor]]:
    """(plain model name, tensor) in the model's parameter order: an adapted module's weight is W + B A * alpha / r
    (peft's own delta, so fan-in/fan-out and scaling are its), other parameters as they are; adapter tensors never.
    `changed_only`: the layers with adapted weights, whole (what the engines need; the others never change); `only`:
    just these plain names (no delta computed for the others)."""
    for name, p, m in _merge_plan(model, changed_only, only):
        if m is None:
            yield name, p.detach()
            continue
        with torch.no_grad():
            delta = m.get_delta_weight(ADAPTER) if ADAPTER in m.active_adapters and not m.merged else 0
            yield name, (p.detach() + delta).to(p.dtype)


def merged_meta(model: torch.nn.Module, changed_only: bool) -> List[Tuple[str, str, Tuple[int, ...]]]:
    """`merged_params`' names, dtypes and shapes without merging anything (a merged weight is its base's shape)."""
    return [(n, str(p.dtype).replace("torch.", ""), tuple(p.shape)) for n, p, _ in _merge_plan(model, changed_only, None)]


def merged_state(model: torch.nn.Module, changed_only: bool = False) -> Dict[str, torch.Tensor]:
    return {n: t.cpu().clone() for n, t in merged_params(model, changed_only)}
