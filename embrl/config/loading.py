"""Loading: schema defaults <- YAML preset (with its `base` chain) <- dotted `key=value` overrides, each layer's keys
checked against the schema (an unknown key is named with the closest valid one), then validated (checks.py).

A command above embrl loads its own sections with `schema`: a subclass of EmbrlConfig whose SECTIONS give their rules
(launch/repro_config.py). A preset may hold another command's section: `skip` names the sections this command drops
unread (from the presets and the overrides alike)."""

from __future__ import annotations

import difflib
import os
from typing import Any, Iterable, List, Optional

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from embrl.config.checks import validate
from embrl.config.schema import EmbrlConfig
from embrl.errors import ConfigError

_BASE_KEY = "base"  # a preset may name another preset (relative path) that it extends


def _leaf_keys(node: Any, prefix: str = "") -> List[str]:
    keys = []
    if isinstance(node, DictConfig):
        for k in node.keys():
            sub = f"{prefix}.{k}" if prefix else str(k)
            child = node._get_node(k)
            if isinstance(child, DictConfig):
                keys.append(sub)
                keys.extend(_leaf_keys(child, sub))
            else:
                keys.append(sub)
    return keys


def _unknown_key_error(key: str, known: List[str], where: str) -> ConfigError:
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    hint = f"; did you mean '{close[0]}'?" if close else ""
    return ConfigError(f"unknown config key '{key}' ({where}){hint}")


def check_keys(data: Any, schema: DictConfig, where: str, prefix: str = "") -> None:
    """Unknown keys are named with the closest valid one, before OmegaConf's less helpful error."""
    if isinstance(data, DictConfig):
        data = OmegaConf.to_container(data, resolve=False)  # interpolations are resolved (and checked) at the end
    if not isinstance(data, dict):
        return
    known = _leaf_keys(schema)
    for k, v in data.items():
        full = f"{prefix}.{k}" if prefix else str(k)
        if full not in known:
            raise _unknown_key_error(full, known, where)
        if isinstance(v, dict) and isinstance(OmegaConf.select(schema, full), DictConfig):
            check_keys(v, schema, where, full)


def _load_yaml(path: str, seen: tuple = ()) -> DictConfig:
    if not os.path.isfile(path):
        raise ConfigError(f"config file not found: {path}")
    if path in seen:
        raise ConfigError(f"config file {path} extends itself through '{_BASE_KEY}'")
    try:
        data = OmegaConf.load(path)
    except Exception as e:  # yaml errors carry the line
        raise ConfigError(f"cannot parse config file {path}: {e}") from e
    if not isinstance(data, DictConfig):
        raise ConfigError(f"config file {path} must hold a mapping at the top level")
    base = data.pop(_BASE_KEY, None)
    if base is None:
        return data
    base_path = os.path.join(os.path.dirname(os.path.abspath(path)), str(base))
    return OmegaConf.merge(_load_yaml(base_path, seen + (path,)), data)


def parse_overrides(overrides: List[str]) -> DictConfig:
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}' is not of the form key=value")
    try:
        return OmegaConf.from_dotlist(list(overrides))
    except Exception as e:  # OmegaConf's own errors and YAML parser errors of a value such as "[1,2"
        raise ConfigError(f"cannot parse overrides {overrides}: {e}") from e


def _merge_one(cfg: DictConfig, layer: DictConfig, where: str) -> DictConfig:
    try:
        return OmegaConf.merge(cfg, layer)
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or "?"
        msg = str(e).splitlines()[0]
        raise ConfigError(f"bad value for config key '{key}' ({where}): {msg}") from e


def _overlay(cfg: DictConfig, overrides: List[str], where: str, schema: type) -> DictConfig:
    layer = parse_overrides(list(overrides))
    check_keys(layer, OmegaConf.structured(schema), where)
    return _merge_one(cfg, layer, where)


def _validated(cfg: DictConfig) -> EmbrlConfig:
    try:
        obj = OmegaConf.to_object(cfg)
    except OmegaConfBaseException as e:  # e.g. an interpolation ${...} that names no key
        key = getattr(e, "full_key", None) or "?"
        raise ConfigError(f"bad value for config key '{key}': {str(e).splitlines()[0]}") from e
    validate(obj)
    return obj


def _not_skipped(overrides: Iterable[str], skip: Iterable[str]) -> List[str]:
    skip = set(skip)
    return [o for o in overrides if "=" not in o or o.split("=", 1)[0].strip().split(".", 1)[0] not in skip]


def with_overrides(cfg: EmbrlConfig, overrides: List[str], where: str) -> EmbrlConfig:
    """cfg with dotted `key=value` overrides applied (named `where` in errors), validated again."""
    return _validated(_overlay(OmegaConf.structured(cfg), overrides, where, type(cfg)))


def load_config(path: Optional[str] = None, overrides: Optional[List[str]] = None, schema: type = EmbrlConfig,
                skip: Iterable[str] = ()) -> EmbrlConfig:
    """Schema defaults <- YAML preset (with its `base` chain) <- dotted overrides, then validate. `schema`: EmbrlConfig or
    a subclass with a command's own sections; `skip`: top-level sections of other commands, dropped unread."""
    cfg = OmegaConf.structured(schema)
    if path:
        layer = _load_yaml(path)
        for key in skip:
            layer.pop(key, None)
        check_keys(layer, OmegaConf.structured(schema), path)
        cfg = _merge_one(cfg, layer, path)
    overrides = _not_skipped(overrides or [], skip)
    if overrides:
        cfg = _overlay(cfg, overrides, "command line", schema)
    return _validated(cfg)


def to_yaml(cfg: EmbrlConfig) -> str:
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))


def to_dict(cfg: EmbrlConfig) -> dict:
    return OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)

