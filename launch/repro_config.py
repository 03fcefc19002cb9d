"""The config of `embrl repro mini` (launch/repro.py): its own section `repro.*` on top of embrl's schema, with the
ranges, choices and checks of its keys. `load_repro_config` loads a preset with it; every other command skips a
preset's `repro:` section (launch/cli.py)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import ClassVar, Dict, List, Optional

from omegaconf import OmegaConf

from embrl.config import ConfigError, EmbrlConfig, Section, check_keys, load_config, parse_overrides
from embrl.config.ranges import LR, NONNEG, POS, SEED, Range
from embrl.filenames import under


@dataclass
class ReproConfig:
    """`embrl repro mini`: base -> SFT -> SFT->SFT and SFT->RFT on CPU, evaluated interactively."""

    out_dir: str = "runs/repro_mini"
    seeds: List[int] = field(default_factory=lambda: [0, 1, 2])
    sft_trajectories: int = 140  # of the shipped train subset, for SFT (the rest feeds RFT / the extra SFT)
    extra_trajectories: int = 140  # the same extra data for SFT->SFT (as SFT rows) and SFT->RFT (as RFT samples)
    rft_action_space: str = "rft225"  # rft225 (the paper) | eb_alfred (the evaluation's vocabulary)
    eval_episodes_per_subset: int = 10
    eval_src: str = "data/alfred/alfred_subset_valid_seen.jsonl"
    eval_splits: Optional[str] = None  # EmbodiedBench's eb_alfred_splits.json (then eval_src must be ALFRED valid_seen)
    # a model from scratch first learns to read instruction and history on the prompts' tails (short, ~10x cheaper),
    # then SFT on the full prompts; 0 = no warm-up
    warmup_epochs: float = 0.0
    warmup_user_from: str = "## Now the human instruction is:"
    warmup_learning_rate: float = 1.0e-3
    # one base + SFT model (built with the first seed) for every seed; the seeds then vary SFT->SFT, RFT and the
    # evaluation. The SFT of a from-scratch model is the costly stage on CPU.
    shared_sft: bool = False
    # start from models trained elsewhere (e.g. a longer SFT than fits one repro run): then no base/SFT is trained
    # here and every seed shares them. base_model alone: a pretrained base that the repro's SFT starts from
    base_model: Optional[str] = None
    sft_model: Optional[str] = None
    # trajectories for SFT->SFT and SFT->RFT (default: the part of data.src alternated away from SFT); with
    # sft_model, point this at trajectories that SFT did not train on
    extra_src: Optional[str] = None
    # more SFT trajectories: every row of this file joins the SFT trajectories taken from data.src (none may be an
    # extra trajectory); e.g. data/alfred/alfred_subset_train_more.jsonl, 100 train trajectories outside the subset
    sft_more_src: Optional[str] = None
    # tiny: each seed's base is a small model from random weights (model.tiny); model: the pretrained model at
    # model.path (e.g. SmolLM2 from `embrl model import-gguf`), which SFT starts from
    base_from: str = "tiny"
    # which models to build and evaluate (an ablation of RFT needs only sft_rft; base and sft are still loaded)
    models: List[str] = field(default_factory=lambda: ["base", "sft", "sft_sft", "sft_rft"])
    # sft_rft_online in `models`: RFT from the same SFT model on the same extra trajectories with the environment in
    # the loop (reward.mode=online), stopped at the tokens the seed's offline SFT->RFT generated (rft.max_generated_tokens;
    # null budget when sft_rft is not run: rft.max_steps decides). These dotted overrides apply to that stage only
    # (e.g. "reward.progress_weight=1.0", "filter.enabled=false")
    online_overrides: List[str] = field(default_factory=list)
    extra_spread: bool = True  # take the extra trajectories evenly over the alternate half (every task type), not its first rows
    # the same for the SFT trajectories: below 140 the first rows of their half hold only the first task types (the
    # shipped subset is ordered by type: 100 took 5 of 7, none of pick_heat or pick_two)
    sft_spread: bool = False
    # rerun into the same out_dir and keep the stages that finished (SFT->SFT model, final RFT checkpoint at
    # rft.max_steps, evaluation summaries); delete a stage's directory to redo it
    reuse: bool = False
    # the share of expert answers (SFT rows, the model's tokenizer) that rollout.generate_max_len or eval.max_new_tokens
    # may cut before the repro refuses to start (embrl/data/target_room.py); 1 = no check (the fast presets' lengths
    # are shrunk on purpose)
    max_cut_answers: float = 0.1
    # EmbodiedBench's habitat configs: every model is also evaluated on the six generated EB-Habitat sets, the
    # paper's out-of-domain (unseen) half; nothing under it may feed SFT or RFT. null: EB-ALFRED only
    habitat_src: Optional[str] = None
    habitat_episodes_per_subset: Optional[int] = None  # null: repro.eval_episodes_per_subset


REPRO_MODELS = ("base", "sft", "sft_sft", "sft_rft", "sft_rft_online")
# what the repro sets for its online stage: an override of these would change what is compared (or where it is written)
_ONLINE_OWNED = ("reward.mode", "rft.max_generated_tokens", "online.src", "online.protocol", "model.", "logging.output_dir", "checkpoint.",
                 "data.src", "data.protocol", "data.prompt_dir", "data.n_shot", "repro.")

RANGES: Dict[str, Range] = {
    "repro.seeds": SEED, "repro.sft_trajectories": POS, "repro.extra_trajectories": POS,
    "repro.eval_episodes_per_subset": POS, "repro.max_cut_answers": Range(0, 1), "repro.warmup_epochs": NONNEG, "repro.warmup_learning_rate": LR,
    "repro.habitat_episodes_per_subset": POS,
}
CHOICES = {
    "repro.rft_action_space": ("rft225", "eb_alfred"),
    "repro.base_from": ("tiny", "model"),
}


def _check_online_overrides(cfg: "ReproRunConfig") -> None:
    R = cfg.repro
    if "sft_rft_online" not in R.models:
        if R.online_overrides:
            raise ConfigError("'repro.online_overrides' applies to the sft_rft_online stage, which 'repro.models' does not run "
                              f"({list(R.models)}): add sft_rft_online or drop the overrides")
        return
    if R.rft_action_space != "eb_alfred":
        raise ConfigError("sft_rft_online plays EB-ALFRED episodes in the evaluation's vocabulary: set 'repro.rft_action_space'=eb_alfred "
                          f"(got {R.rft_action_space}) so that the offline SFT->RFT beside it is comparable")
    check_keys(parse_overrides(list(R.online_overrides)), OmegaConf.structured(EmbrlConfig), "repro.online_overrides")
    for key in (k.split("=", 1)[0].strip() for k in R.online_overrides):
        if any(key == o or (o.endswith(".") and key.startswith(o)) for o in _ONLINE_OWNED):
            raise ConfigError(f"'repro.online_overrides' may not set '{key}': the repro sets it for the online stage (the same SFT "
                              "model, trajectories, protocol and budget as the offline stage, its own output directory)")


def check_repro(cfg: "ReproRunConfig") -> None:
    """The section's cross-field rules, run with embrl's at every load (no file is read: see check_inputs)."""
    R = cfg.repro
    bad = [m for m in R.models if m not in REPRO_MODELS]
    if bad or not R.models:
        raise ConfigError(f"'repro.models' must be a non-empty list of {', '.join(REPRO_MODELS)} (got {list(R.models)})")
    if R.warmup_epochs < 0:
        raise ConfigError(f"'repro.warmup_epochs' must be >= 0 (got {R.warmup_epochs}; 0 = no warm-up)")
    if R.habitat_src is None and R.habitat_episodes_per_subset is not None:
        raise ConfigError("'repro.habitat_episodes_per_subset' is only used with 'repro.habitat_src' (the EB-Habitat configs)")
    _check_online_overrides(cfg)


@dataclass
class ReproRunConfig(EmbrlConfig):
    """What `embrl repro mini` runs on: embrl's config and the repro's own section."""

    repro: ReproConfig = field(default_factory=ReproConfig)

    SECTIONS: ClassVar[Dict[str, Section]] = {"repro": Section(RANGES, CHOICES, check_repro)}


def load_repro_config(path: Optional[str] = None, overrides: Optional[List[str]] = None) -> ReproRunConfig:
    return load_config(path, overrides, schema=ReproRunConfig)


def _check_habitat(cfg: ReproRunConfig) -> None:
    R = cfg.repro
    from embrl.envs.habitat_tasks import HabitatDataError, load_habitat

    if not os.path.isdir(R.habitat_src):
        raise ConfigError("'repro.habitat_src' must be the directory of EmbodiedBench's habitat configs (instructions.yaml, "
                          f"dataset.yaml, habitat_examples.json); not a directory: {R.habitat_src}")
    try:
        load_habitat(R.habitat_src)
    except HabitatDataError as e:
        raise ConfigError(f"'repro.habitat_src': {e}") from e
    # EB-Habitat is the out-of-domain half: SFT and RFT must never read from it
    for key, path in (("data.src", cfg.data.src), ("repro.extra_src", R.extra_src), ("repro.sft_more_src", R.sft_more_src),
                      ("repro.out_dir", R.out_dir)):
        if path is not None and under(path, R.habitat_src):
            raise ConfigError(f"'{key}' ({path}) is under 'repro.habitat_src' ({R.habitat_src}): no EB-Habitat data may "
                              "enter SFT or RFT")


def check_inputs(cfg: ReproRunConfig) -> None:
    """The files the repro's own keys name (the models it starts from, the extra trajectories, EB-Habitat's configs),
    before anything trains; the stages' inputs are launch/inputs.py's."""
    R = cfg.repro
    for key in ("base_model", "sft_model", "extra_src", "sft_more_src"):
        path = getattr(R, key)
        if path is not None and not os.path.exists(path):
            raise ConfigError(f"'repro.{key}' does not exist: {path}")
    for key in ("base_model", "sft_model"):
        path = getattr(R, key)
        if path is not None and not os.path.isfile(os.path.join(path, "config.json")):
            raise ConfigError(f"'repro.{key}' must be an HF model directory (no config.json in {path})")
    if R.habitat_src is not None:
        _check_habitat(cfg)
