"""The offline rule-based reward: format (max 0.5) + progressive prefix accuracy (max 1.0).

REWARD_SPEC.md is the specification; the paper's eq. 6-10. Plain functions on plain data.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

from embrl.errors import ConfigError
from embrl.plan import REQUIRED_KEYS, is_int_id, normalize_name, parse_label, parse_response, plan_items
from embrl.safe_io import warn

PACKAGED_ACTION_MAP = os.path.join(os.path.dirname(__file__), "assets", "alfred_action_map.json")


@dataclass(frozen=True)
class RewardRules:
    format_weights: tuple = (0.25, 0.125, 0.125)  # structure, valid, match: the paper's 2:1:1, max 0.5
    strip_code_fence: bool = True
    single_step_penalty: float = 0.0
    accuracy_curve: str = "progressive"

    @classmethod
    def from_config(cls, reward_cfg: Any) -> "RewardRules":
        return cls(
            format_weights=tuple(float(x) for x in reward_cfg.format_weights),
            strip_code_fence=bool(reward_cfg.strip_code_fence),
            single_step_penalty=float(reward_cfg.single_step_penalty),
            accuracy_curve=str(reward_cfg.accuracy_curve),
        )


@dataclass
class SampleScore:
    format_reward: float
    accuracy_reward: float
    reward: float
    reason: str  # ok | empty | parse_error | not_object | no_plan | missing_keys | invalid_items | unknown_actions
    matched_prefix: int = 0
    label_len: int = 0


@lru_cache(maxsize=16)
def _load_action_map_cached(path: str) -> Dict[int, str]:
    with open(path) as f:
        raw = json.load(f)
    return {int(k): normalize_name(v) for k, v in raw.items()}


def load_action_map(path: Optional[str] = None) -> Dict[int, str]:
    """id -> lower-cased action name; the packaged 225-action RFT map by default."""
    return _load_action_map_cached(os.path.abspath(path or PACKAGED_ACTION_MAP))


def check_action_map(path: Optional[str]) -> None:
    """`reward.action_map`, before anything starts: a JSON object of id -> action name."""
    if not path:
        return
    if not os.path.isfile(path):
        raise ConfigError(f"'reward.action_map' file not found: {path}")
    try:
        load_action_map(path)
    except (ValueError, TypeError, AttributeError, RecursionError) as e:
        raise ConfigError(f"'reward.action_map' {path} must be a JSON object of id -> action name "
                          f"(e.g. {{\"0\": \"goto alarmclock\"}}): {type(e).__name__}: {e}") from e


def check_inputs(cfg: Any) -> None:
    """The files `reward.*` names (the action map and the reward file), before anything starts."""
    check_action_map(cfg.reward.action_map)
    if cfg.reward.reward_file and not os.path.isfile(cfg.reward.reward_file):
        raise ConfigError(f"'reward.reward_file' file not found: {cfg.reward.reward_file}")


def format_reward(obj: Optional[dict], action_map: Mapping[int, str], weights: Sequence[float]) -> tuple:
    """Returns (reward, reason). eq. 7: structure + valid fraction + id/name match fraction."""
    if obj is None:
        return 0.0, "parse_error"
    w_structure, w_valid, w_match = weights
    has_all = all(k in obj for k in REQUIRED_KEYS)
    score = w_structure if has_all else 0.0
    plan = plan_items(obj)
    if not plan:
        return score, "no_plan"
    valid = match = 0
    for item in plan:
        if not isinstance(item, dict):
            continue
        aid, name = item.get("action_id"), item.get("action_name")
        if is_int_id(aid) and isinstance(name, str):
            valid += 1
            if action_map.get(aid) == normalize_name(name):
                match += 1
    score += w_valid * valid / len(plan) + w_match * match / len(plan)
    if not has_all:
        reason = "missing_keys"
    elif valid < len(plan):
        reason = "invalid_items"
    elif match < len(plan):
        reason = "unknown_actions"
    else:
        reason = "ok"
    return score, reason


def matched_prefix(plan: Optional[list], gold: Sequence[str]) -> int:
    """Longest common prefix of predicted and expert action names; a malformed item is a mismatch."""
    if not plan:
        return 0
    n = 0
    for item, want in zip(plan, gold):
        name = item.get("action_name") if isinstance(item, dict) else None
        if not isinstance(name, str) or normalize_name(name) != want:
            break
        n += 1
    return n


def accuracy_reward(plan: Optional[list], gold: Sequence[str], curve: str = "progressive", single_step_penalty: float = 0.0) -> tuple:
    """Returns (reward, n). eq. 8-9: progressive n(n+1)/(k(k+1)) or linear n/k; k = 0 gives 0."""
    k = len(gold)
    if k == 0:
        return 0.0, 0
    n = matched_prefix(plan, gold)
    if curve == "linear":
        r = n / k
    else:
        r = n * (n + 1) / (k * (k + 1))
    if k == 1 and plan is not None and len(plan) > 1:
        r -= single_step_penalty
    return r, n


def score_response(response: str, label: Any, action_map: Mapping[int, str], rules: RewardRules = RewardRules()) -> SampleScore:
    """R = R_format + R_accuracy for one sample; never raises on the response."""
    gold = [normalize_name(x) for x in parse_label(label)]
    parsed = parse_response(response, rules.strip_code_fence)
    if parsed.obj is None:
        return SampleScore(0.0, 0.0, 0.0, parsed.reason, 0, len(gold))
    fmt, reason = format_reward(parsed.obj, action_map, rules.format_weights)
    acc, n = accuracy_reward(plan_items(parsed.obj), gold, rules.accuracy_curve, rules.single_step_penalty)
    return SampleScore(fmt, acc, fmt + acc, reason, n, len(gold))


def score_batch(responses: Sequence[str], labels: Sequence[Any], action_map: Mapping[int, str], rules: RewardRules = RewardRules()) -> List[SampleScore]:
    return [score_response(r, lab, action_map, rules) for r, lab in zip(responses, labels)]


# ---------------------------------------------------------------------------------------- OpenRLHF contract


def make_reward_func(action_map: Optional[Mapping[int, str]] = None, rules: RewardRules = RewardRules()) -> Callable:
    """embrl's reward with OpenRLHF's `reward_func(queries, prompts, labels)` contract.

    `queries` are prompt + response texts as the engine returns them; the assistant header split in
    `parse_response` finds the response part.
    """
    amap = action_map if action_map is not None else load_action_map()

    def reward_func(queries, prompts, labels):
        import torch

        scores = score_batch(list(queries), list(labels), amap, rules)
        rewards = torch.tensor([s.reward for s in scores], dtype=torch.float32)
        return {
            "rewards": rewards,
            "scores": rewards.clone(),
            "extra_logs": {
                "format_rewards": torch.tensor([s.format_reward for s in scores], dtype=torch.float32),
                "accuracy_rewards": torch.tensor([s.accuracy_reward for s in scores], dtype=torch.float32),
            },
        }

    return reward_func


reward_func = make_reward_func()  # importable by OpenRLHF's --remote_rm_url <path to this file>


def load_reward_file(path: str) -> Callable:
    """A user reward from a Python file that defines `reward_func(queries, prompts, labels)`."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"reward file not found: {path}")
    spec = importlib.util.spec_from_file_location("embrl_user_reward", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    fn = getattr(module, "reward_func", None)
    if not callable(fn):
        raise AttributeError(f"reward file {path} defines no callable reward_func(queries, prompts, labels)")
    return fn


# a reward past this size is a bug in the reward file, and sums of squares of it would overflow the advantage
MAX_ABS_REWARD = 1e9


def _number(v: Any) -> tuple:
    """(float, None) for a finite number, else (0.0, why): a NaN, an inf, None or a string from a user's reward
    must not reach the advantage or a JSON output (NaN is not JSON)."""
    if isinstance(v, (str, bytes)) or v is None:
        return 0.0, f"not a number ({type(v).__name__} {v!r:.40})"
    try:
        x = float(v)
    except (TypeError, ValueError):
        return 0.0, f"not a number ({type(v).__name__})"
    if not math.isfinite(x) or abs(x) > MAX_ABS_REWARD:
        return 0.0, f"{x!r} (not a finite number within +-{MAX_ABS_REWARD:g})"
    return x, None


def checked_reward_func(fn: Callable, queries: Sequence[str], prompts: Sequence[str],
                        labels: Sequence[Any]) -> Tuple[Dict[str, List[float]], Dict[int, str]]:
    """Calls an OpenRLHF-style reward and turns its tensors/lists into plain floats, checking the shape. A value
    that is not a finite number becomes 0.0; the second result maps each row whose reward that was to why (a
    logged value's is a warning). A call that
    raises or returns the wrong shape raises (a broken reward file must stop a run, not train on zeros)."""
    out = fn(list(queries), list(prompts), list(labels))
    if not isinstance(out, dict) or "rewards" not in out:
        raise ValueError("reward_func must return a dict with 'rewards' (and optionally 'scores', 'extra_logs')")
    problems: Dict[int, str] = {}

    def as_list(x, what):
        if isinstance(x, (str, bytes)) or not (hasattr(x, "tolist") or hasattr(x, "__iter__")):
            raise ValueError(f"reward_func returned {type(x).__name__} as {what}; give a list or tensor of numbers")
        vals = x.tolist() if hasattr(x, "tolist") else list(x)
        if not isinstance(vals, list) or len(vals) != len(queries):
            n = len(vals) if isinstance(vals, list) else 1
            raise ValueError(f"reward_func returned {n} {what} for {len(queries)} queries")
        nums = []
        for i, v in enumerate(vals):
            x, why = _number(v)
            if why and what == "rewards":
                problems[i] = f"rewards[{i}] is {why}; scored 0"
            elif why:  # a logged value only: said once here, the caller acts on rewards alone
                warn(f"'reward.reward_file': {what}[{i}] of {len(queries)} is {why}; logged as 0")
            nums.append(x)
        return nums

    result = {"rewards": as_list(out["rewards"], "rewards")}
    result["scores"] = as_list(out["scores"], "scores") if "scores" in out else list(result["rewards"])
    extra = out.get("extra_logs") or {}
    if not isinstance(extra, dict):
        raise ValueError(f"reward_func returned {type(extra).__name__} as 'extra_logs'; give a dict of name -> values")
    for k, v in extra.items():
        result[k] = as_list(v, f"extra_logs[{k!r}]")
    return result, problems


def call_reward_func(fn: Callable, queries: Sequence[str], prompts: Sequence[str], labels: Sequence[Any]) -> Dict[str, List[float]]:
    """`checked_reward_func`'s values; each value it set to 0 is a warning on stderr."""
    result, problems = checked_reward_func(fn, queries, prompts, labels)
    for i, why in sorted(problems.items()):
        warn(f"'reward.reward_file': query {i} of {len(queries)}: {why}")
    return result
