"""What each key's value may be: the range of every numeric key (checked first, so no check after it meets a NaN)
and the choices of the string keys that take one of a few values."""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Tuple

from embrl.config.schema import EmbrlConfig
from embrl.errors import ConfigError


@dataclass(frozen=True)
class Range:
    """Where a numeric key (or each item of a numeric list) may lie; NaN and infinities never do."""

    lo: Optional[float] = None
    hi: Optional[float] = None
    lo_open: bool = False
    hi_open: bool = False

    def violates(self, x: Any) -> bool:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            return True
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return True
        return self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi)

    def text(self) -> str:
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        return f"{'(' if self.lo_open or self.lo is None else '['}{lo}, {hi}{')' if self.hi_open or self.hi is None else ']'}"


POS = Range(1)  # counts and sizes
NONNEG = Range(0)
FRACTION = Range(0, 1)
RATIO = Range(0, 1, hi_open=True)  # warm-up and held-out fractions: 1 would leave nothing to train on
SEED = Range(0, 2**32 - 1)  # numpy and torch seeds
LR = Range(0, 1)
SECONDS = Range(0, lo_open=True)
PROB = Range(0, 1)
# token lengths: a model's context (embrl/models/context.py checks that) is far below this; 10**20 must not reach an
# allocator
TOKENS = Range(1, 2**20)
TINY = {"vocab_size": 262_144, "hidden_size": 8192, "num_hidden_layers": 128, "num_attention_heads": 128, "num_key_value_heads": 128,
        "intermediate_size": 65_536, "max_position_embeddings": 2**20, "vision_depth": 64, "vision_hidden_size": 8192,
        "vision_num_heads": 128, "vision_intermediate_size": 65_536, "tokenizer_corpus_trajectories": 1_000_000}

# every numeric key of the schema; tests/unit/test_config_ranges.py checks that none is missing. A key typed Optional may
# also be null.
RANGES: Dict[str, Range] = {
    "model.image_min_pixels": POS, "model.image_max_pixels": POS,
    **{f"model.tiny.{k}": Range(1, hi) for k, hi in TINY.items() if k != "tokenizer_corpus_trajectories"},
    "model.tiny.tokenizer_corpus_trajectories": Range(0, TINY["tokenizer_corpus_trajectories"]),  # 0: the action vocabularies alone
    "model.tiny.seed": SEED,
    "data.prompt_max_len": TOKENS, "data.max_samples": POS, "data.seed": SEED, "data.sft_replan_rows": NONNEG, "data.sft_step_rows": NONNEG,
    "rollout.num_engines": POS, "rollout.tensor_parallel_size": POS, "rollout.gpu_memory_utilization": Range(0, 1, lo_open=True),
    "rollout.n_samples_per_prompt": POS, "rollout.micro_rollout_batch_size": POS,
    "rollout.temperature": NONNEG, "rollout.top_p": Range(0, 1, lo_open=True), "rollout.top_k": Range(-1),
    "rollout.generate_max_len": TOKENS, "rollout.max_model_len": TOKENS, "rollout.seed": SEED, "rollout.start_timeout_s": SECONDS,
    "rollout.sync_timeout_s": SECONDS, "rollout.ipc_bucket_mib": Range(0, lo_open=True),
    "rollout.mock.accuracy": PROB, "rollout.mock.per_prompt_spread": PROB, "rollout.mock.format_error_rate": PROB,
    "rollout.mock.learn_rate": NONNEG, "rollout.mock.latency_base_s": NONNEG, "rollout.mock.latency_per_token_s": NONNEG,
    "rollout.mock.straggler_prob": PROB, "rollout.mock.straggler_factor": Range(1),
    "learner.zero_stage": Range(0, 3), "learner.num_nodes": POS, "learner.num_gpus_per_node": POS,
    "learner.learning_rate": LR, "learner.lr_warmup_ratio": RATIO, "learner.adam_betas": RATIO,
    "learner.weight_decay": NONNEG, "learner.max_norm": Range(0, lo_open=True), "learner.seed": SEED,
    "learner.lora_rank": NONNEG, "learner.lora_alpha": Range(0, lo_open=True), "learner.lora_dropout": RATIO, "learner.lora_layers": POS,
    "reference.num_nodes": POS, "reference.num_gpus_per_node": POS,
    "resources.num_cpus": Range(1, 4096), "resources.actor_num_cpus": Range(0, lo_open=True), "resources.actor_threads": POS, "resources.placement_timeout_s": SECONDS, "resources.gpu_memory_gib": Range(1, 4096),
    "rft.rollout_batch_size": POS, "rft.train_batch_size": POS, "rft.micro_train_batch_size": POS, "rft.max_epochs": POS,
    "rft.num_episodes": POS, "rft.max_steps": POS, "rft.max_generated_tokens": POS, "rft.eps_clip_low": RATIO, "rft.eps_clip_high": NONNEG,
    "rft.init_kl_coef": NONNEG, "rft.max_generation_rounds": POS, "rft.max_staleness": NONNEG,
    "rft.tis_cap": Range(0, lo_open=True), "rft.seed": SEED,
    "reward.format_weights": Range(0, 0.5), "reward.single_step_penalty": Range(0, 1),
    "reward.progress_weight": Range(0, 1), "reward.turn_format_weight": Range(0, 2),
    "online.num_env_workers": POS, "online.env_num_cpus": Range(0, lo_open=True), "online.max_tasks": POS, "online.habitat_seed": SEED,
    "online.max_env_steps": POS, "online.max_invalid_actions": POS, "online.max_planner_steps": POS,
    "filter.lower": FRACTION, "filter.upper": FRACTION, "experimental.partial_group": NONNEG,
    "experimental.partial_min_pass": FRACTION, "experimental.history_decay": FRACTION,
    "logging.log_every": POS,
    "checkpoint.save_steps": POS, "checkpoint.max_keep": NONNEG,
    "sft.cutoff_len": TOKENS, "sft.max_samples": POS, "sft.num_train_epochs": NONNEG, "sft.learning_rate": LR,
    "sft.warmup_ratio": RATIO, "sft.per_device_batch_size": POS, "sft.grad_accum_steps": POS, "sft.zero_stage": Range(0, 3),
    "sft.image_max_pixels": POS, "sft.eval_fraction": RATIO, "sft.seed": SEED, "sft.save_steps": POS, "sft.max_keep": NONNEG,
    "eval.max_episodes": POS, "eval.max_env_steps": POS, "eval.max_invalid_actions": NONNEG, "eval.max_new_tokens": TOKENS,
    "eval.temperature": NONNEG, "eval.seed": SEED, "eval.habitat_seed": SEED, "eval.n_shot": NONNEG, "eval.batch_size": POS, "eval.record_calls": NONNEG, "data.n_shot": NONNEG,
}

CHOICES: Dict[str, Tuple[str, ...]] = {
    "model.kind": ("qwen2", "qwen2_5_vl"),
    "model.dtype": ("float32", "bfloat16"),
    # transformers resolves any other name through the hub's kernel loader, which this project never reaches for
    "model.attn_implementation": ("eager", "sdpa", "flash_attention_2"),
    "data.annotation": ("first", "all", "seeded"),
    "data.action_space": ("rft225", "eb_alfred"),
    "data.prompt_template": ("rft", "eb_alfred", "eb_habitat"),
    "data.overlong": ("drop", "truncate", "error"),
    "data.sft_target": ("annotated", "compact"),
    "data.sft_plan_order": ("id_first", "name_first"),
    "data.protocol": ("embrl_v0", "embodiedbench"),
    "data.prompt_actions": ("all", "scene"),
    "data.action_list_order": ("id_first", "name_first"),
    "data.expert_find": ("receptacle", "object"),
    "rollout.backend": ("mock", "hf", "vllm"),
    "rollout.sync_backend": ("nccl", "ipc", "object_store"),
    "learner.backend": ("torch", "deepspeed"),
    "learner.lr_scheduler": ("constant", "constant_with_warmup", "cosine"),
    "rft.advantage_estimator": ("group_norm", "dr_grpo"),
    "rft.kl_estimator": ("k1", "k2", "k3"),
    "rft.loss_agg": ("seq-mean-token-mean", "token-mean"),
    "rft.importance_correction": ("none", "tis"),
    "rft.old_logprobs": ("auto", "pass"),
    "reward.accuracy_curve": ("progressive", "linear"),
    "reward.mode": ("offline", "online"),
    "online.protocol": ("embodiedbench", "embrl_v0"),
    "online.domain": ("eb_alfred", "eb_habitat"),
    "filter.metric": ("full_match_fraction", "mean_accuracy"),
    "experimental.partial_rule": ("feasible", "prefix", "history"),
    "sft.overlong": ("truncate", "drop"),
    "sft.lr_scheduler": ("constant", "cosine"),
    "eval.policy": ("model", "expert", "random"),
    "eval.domain": ("eb_alfred", "eb_habitat"),
    "eval.protocol": ("embodiedbench", "embrl_v0"),
    "eval.episode_pick": ("first", "spread"),
    "eval.put_count_scope": ("subset", "episode"),
    "eval.backend": ("hf", "vllm"),
}


def value_at(cfg: Any, key: str) -> Any:
    """The value of a dotted key."""
    obj: Any = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


def numeric_keys(cls: type = None, prefix: str = "") -> Dict[str, Tuple[bool, bool]]:
    """Dotted key -> (may be null, is a list) for every int/float field of the schema (EmbrlConfig, or a subclass
    of it with a command's own sections)."""
    cls = cls or EmbrlConfig
    out: Dict[str, Tuple[bool, bool]] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            out.update(numeric_keys(t, f"{prefix}{f.name}."))
            continue
        args = typing.get_args(t)
        nullable = type(None) in args
        inner = [a for a in args if a is not type(None)]
        base = inner[0] if nullable and len(inner) == 1 else t
        is_list = typing.get_origin(base) in (list, List)
        item = typing.get_args(base)[0] if is_list else base
        if item in (int, float):
            out[f"{prefix}{f.name}"] = (nullable, is_list)
    return out


def check_ranges(cfg: Any, ranges: Mapping[str, Range] = RANGES) -> None:
    for key, (nullable, is_list) in numeric_keys(type(cfg)).items():
        rng = ranges.get(key)
        if rng is None:  # a new numeric key without a range: tests/unit/test_config_ranges.py fails on it
            continue
        value = value_at(cfg, key)
        if value is None and nullable:
            continue
        items = list(value) if is_list else [value]
        bad = [x for x in items if rng.violates(x)]
        if bad:
            what = "every item of " if is_list else ""
            extra = " or null" if nullable else ""
            raise ConfigError(f"config key '{key}' is {value!r}; {what}it must be a finite number in {rng.text()}{extra}")


def check_choices(cfg: Any, choices: Mapping[str, Tuple[str, ...]] = CHOICES) -> None:
    for key, allowed in choices.items():
        value = value_at(cfg, key)
        if value not in allowed:
            raise ConfigError(f"config key '{key}' is '{value}'; expected one of {', '.join(allowed)}")
