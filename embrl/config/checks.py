"""Cross-field rules, one short function per section, run after every key's range and choices (ranges.py). Each
error names the keys involved.

Nothing here reads a file: the files a command reads (action maps, reward files, EmbodiedBench's prompt files and
habitat configs, trajectories) are checked by that command before anything starts (launch/inputs.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

from embrl.config.ranges import CHOICES, RANGES, Range, check_choices, check_ranges
from embrl.errors import ConfigError


@dataclass(frozen=True)
class Section:
    """A top-level section that a command above embrl adds to the schema: a field of a subclass of EmbrlConfig that
    names it in its `SECTIONS` class attribute. Its keys' ranges and choices join embrl's; `check` (the whole config)
    runs after embrl's checks."""

    ranges: Mapping[str, Range] = field(default_factory=dict)
    choices: Mapping[str, Tuple[str, ...]] = field(default_factory=dict)
    check: Optional[Callable[[Any], None]] = None


def sections(cfg: Any) -> Dict[str, Section]:
    """The sections cfg's schema adds to embrl's (none for a plain EmbrlConfig)."""
    return dict(getattr(type(cfg), "SECTIONS", {}))


def _data(cfg: Any) -> None:
    d = cfg.data
    if d.prompt_dir is None:
        return
    if d.prompt_actions != "all":
        raise ConfigError(f"'data.prompt_actions'={d.prompt_actions} shortens embrl's template; 'data.prompt_dir' renders "
                          "EmbodiedBench's prompt with its whole action list: unset one of them")
    if d.action_list_order != "id_first":
        raise ConfigError(f"'data.action_list_order'={d.action_list_order} reorders embrl's template; 'data.prompt_dir' renders "
                          "EmbodiedBench's prompt with its own list: unset one of them")
    if d.protocol != "embodiedbench":
        raise ConfigError(f"'data.prompt_dir' ({d.prompt_dir}) renders EmbodiedBench's prompt: it needs 'data.protocol'=embodiedbench "
                          f"(got {d.protocol})")


def _rft(cfg: Any) -> None:
    r, ro, ln = cfg.rft, cfg.rollout, cfg.learner
    dp = ln.num_nodes * ln.num_gpus_per_node
    if r.train_batch_size % (r.micro_train_batch_size * dp) != 0:
        raise ConfigError(
            f"'rft.train_batch_size' ({r.train_batch_size}) must be divisible by 'rft.micro_train_batch_size' "
            f"({r.micro_train_batch_size}) x data-parallel size ({dp} = 'learner.num_nodes' x "
            f"'learner.num_gpus_per_node')"
        )
    if r.train_batch_size % ro.n_samples_per_prompt != 0:
        raise ConfigError(
            f"'rft.train_batch_size' ({r.train_batch_size}) must be a multiple of 'rollout.n_samples_per_prompt' "
            f"({ro.n_samples_per_prompt}): training rounds are made of whole prompt groups"
        )
    if ro.n_samples_per_prompt < 2 and r.advantage_estimator in ("group_norm", "dr_grpo"):
        raise ConfigError("'rollout.n_samples_per_prompt' must be >= 2 for group advantages (a group of one has A = 0)")
    if r.async_rollout and r.max_staleness < 1:
        raise ConfigError("'rft.async_rollout'=true trains on groups one policy version old; it needs 'rft.max_staleness' >= 1 "
                          f"(got {r.max_staleness})")
    ref = cfg.reference
    if r.init_kl_coef > 0 and ref.num_nodes * ref.num_gpus_per_node != 1:
        # OpenRLHF shards its reference over a ZeRO-3 group; embrl's is one actor, which N GPUs would only reserve
        raise ConfigError(f"the reference model is one actor on one GPU: 'reference.num_nodes' x 'reference.num_gpus_per_node' "
                          f"must be 1 with 'rft.init_kl_coef' > 0 (got {ref.num_nodes} x {ref.num_gpus_per_node})")


def _filter(cfg: Any) -> None:
    f = cfg.filter
    if f.lower > f.upper:
        raise ConfigError(f"'filter.lower' ({f.lower}) must be <= 'filter.upper' ({f.upper})")


def _experimental(cfg: Any) -> None:
    x, n, r = cfg.experimental, cfg.rollout.n_samples_per_prompt, cfg.rft
    need = 2 if r.async_rollout else 1
    if x.stream and r.max_staleness < need:
        raise ConfigError(f"'experimental.stream'=true trains what engines generated past the end of a round one round later; with "
                          f"'rft.async_rollout'={str(r.async_rollout).lower()} that needs 'rft.max_staleness' >= {need} "
                          f"(got {r.max_staleness}), or every such group is dropped as stale")
    if not x.partial_group:
        if x.partial_rule == "history":
            raise ConfigError("'experimental.partial_rule'=history decides partly drawn groups: it needs 'experimental.partial_group' "
                              f"(0 < k < 'rollout.n_samples_per_prompt'={n})")
        return
    if x.partial_group >= n:
        raise ConfigError(f"'experimental.partial_group' ({x.partial_group}) must be below 'rollout.n_samples_per_prompt' ({n}), or 0 (off)")
    if not cfg.filter.enabled:
        raise ConfigError("'experimental.partial_group' decides whether a group can still pass the filter; it needs 'filter.enabled'=true")
    if x.partial_rule == "history" and x.partial_min_pass is not None and x.partial_min_pass <= 0:
        raise ConfigError("'experimental.partial_rule'=history with 'experimental.partial_min_pass'=0 finishes every feasible group: "
                          "use partial_rule=feasible, a threshold in (0, 1], or null (auto)")
    if x.stream:
        raise ConfigError("'experimental.partial_group' and 'experimental.stream'=true do not combine yet: a group's two parts must "
                          "come from one policy version, and streaming lets generation run past a weight sync")


def _reward(cfg: Any) -> None:
    w = cfg.reward.format_weights
    if len(w) != 3 or any(x < 0 for x in w):
        raise ConfigError(f"'reward.format_weights' must be three non-negative numbers (got {list(w)})")
    if math.fsum(w) > 0.5 + 1e-12:
        raise ConfigError(f"'reward.format_weights' must sum to at most 0.5, the format reward's maximum (got {list(w)}, sum {math.fsum(w):g})")


def _model(cfg: Any) -> None:
    m = cfg.model
    if m.image_min_pixels > m.image_max_pixels:
        raise ConfigError(f"'model.image_min_pixels' ({m.image_min_pixels}) must be <= 'model.image_max_pixels' ({m.image_max_pixels})")


def _online(cfg: Any) -> None:
    """reward.mode=online (its files: embrl/online.py check_inputs)."""
    if cfg.reward.mode != "online":
        return
    d, o = cfg.data, cfg.online
    if o.domain != "eb_habitat" and d.protocol == "embodiedbench" and d.prompt_dir and o.protocol != "embodiedbench":
        raise ConfigError("'data.prompt_dir' gives the episodes EmbodiedBench's prompt, whose ids are its per-scene ones: set "
                          f"'online.protocol'=embodiedbench (got {o.protocol}) or unset 'data.prompt_dir'")
    if cfg.reward.reward_file:
        raise ConfigError("'reward.reward_file' scores single responses (the offline reward); with 'reward.mode'=online the "
                          "episode's outcome is the reward: unset one of them")
    if cfg.rft.async_rollout:
        raise ConfigError("'reward.mode'=online runs with 'rft.async_rollout'=false (not yet supported together)")
    if cfg.experimental.partial_group or cfg.experimental.stream:
        raise ConfigError("'reward.mode'=online plays whole episode groups through its env workers: 'experimental.partial_group' and "
                          "'experimental.stream' are offline-only (set them to 0 / false)")


def check_lora_zero(backend: str, stage: int, key: str) -> None:
    if backend == "deepspeed" and stage == 3:
        raise ConfigError(f"'learner.lora_rank' > 0 does not work with ZeRO-3 ('{key}'=3): use stage 0-2 or 'learner.backend=torch' "
                          "(the adapters are small; ZeRO-3's partitioning buys nothing for them)")


def _learner(cfg: Any) -> None:
    ln = cfg.learner
    if len(ln.adam_betas) != 2:
        raise ConfigError(f"'learner.adam_betas' must be two numbers (beta1, beta2) (got {list(ln.adam_betas)})")
    if ln.lora_rank > 0:
        mods = ln.lora_target_modules
        if not isinstance(mods, (list, tuple)) or not mods or not all(isinstance(m, str) and m for m in mods):
            raise ConfigError(f"'learner.lora_target_modules' must be a non-empty list of module names (e.g. [q_proj, v_proj]) "
                              f"when 'learner.lora_rank' > 0 (got {mods!r})")
        # the merged weights are computed from whole tensors, which ZeRO-3 partitions (`embrl sft` checks sft.zero_stage)
        check_lora_zero(ln.backend, ln.zero_stage, "learner.zero_stage")


def _sync(cfg: Any) -> None:
    ro, res = cfg.rollout, cfg.resources
    if ro.sync_backend == "nccl" and res.colocate_all and res.use_gpu:
        raise ConfigError("'rollout.sync_backend=nccl' with 'resources.colocate_all=true' puts an engine and the learner on one "
                          "GPU, which NCCL refuses; use 'rollout.sync_backend=ipc' (CUDA IPC) for colocated engines")
    if ro.sync_backend == "ipc" and ro.tensor_parallel_size > 1:
        raise ConfigError("'rollout.sync_backend=ipc' hands each engine the handles of the learner rank on its GPU; with "
                          "'rollout.tensor_parallel_size' > 1 an engine spans several GPUs: use 'rollout.sync_backend=nccl'")
    if ro.sync_backend == "ipc" and not res.colocate_all:
        raise ConfigError("'rollout.sync_backend=ipc' needs the engines colocated: set 'resources.colocate_all=true'")


def _colocation(cfg: Any) -> None:
    ro, ln = cfg.rollout, cfg.learner
    if not cfg.resources.colocate_all:
        return
    gpus, engine_gpus = ln.num_nodes * ln.num_gpus_per_node, ro.num_engines * ro.tensor_parallel_size
    if engine_gpus != gpus:
        raise ConfigError(f"'resources.colocate_all' needs 'rollout.num_engines' x 'rollout.tensor_parallel_size' ({engine_gpus}) "
                          f"to equal 'learner.num_nodes' x 'learner.num_gpus_per_node' ({gpus})")
    if ro.gpu_memory_utilization > 0.5 and cfg.resources.use_gpu:
        raise ConfigError(f"'rollout.gpu_memory_utilization' ({ro.gpu_memory_utilization}) leaves too little memory for the "
                          "colocated learner; use <= 0.5 with 'resources.colocate_all' (the release used 0.3)")


# in this order; a bound of one key alone (> 0, within [0, 1], ...) is its range's, checked before any of them
CHECKS = (_data, _rft, _filter, _experimental, _reward, _model, _online, _learner, _sync, _colocation)


def validate(cfg: Any) -> None:
    """Ranges and choices, then each section's cross-field rules, then those of the sections a command adds."""
    extra = sections(cfg).values()
    check_ranges(cfg, {**RANGES, **{k: v for s in extra for k, v in s.ranges.items()}})
    check_choices(cfg, {**CHOICES, **{k: v for s in extra for k, v in s.choices.items()}})
    for check in CHECKS:
        check(cfg)
    for s in extra:
        if s.check is not None:
            s.check(cfg)
