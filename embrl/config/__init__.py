"""The one config schema of embrl's commands, and its loading and checks.

Configs are OmegaConf structured configs built from the dataclasses of schema.py; YAML presets and dotted
`key=value` overrides merge on top (loading.py), and `validate` checks every key's range and choices (ranges.py),
then the cross-field rules (checks.py), before anything starts. None of them reads a file of another layer: the
commands check the files they read (launch/inputs.py). A command above embrl adds its own sections by subclassing
EmbrlConfig (launch/repro_config.py: `repro.*`).
"""

from embrl.config.checks import CHECKS, Section, check_lora_zero, sections, validate
from embrl.config.loading import check_keys, load_config, parse_overrides, to_dict, to_yaml, with_overrides
from embrl.config.ranges import CHOICES, RANGES, Range, check_choices, check_ranges, numeric_keys, value_at
from embrl.config.schema import (
    CheckpointConfig,
    DataConfig,
    EmbrlConfig,
    EvalConfig,
    FilterConfig,
    LearnerConfig,
    LoggingConfig,
    MockEngineConfig,
    ModelConfig,
    OnlineConfig,
    ReferenceConfig,
    ResourcesConfig,
    RewardConfig,
    RFTConfig,
    RolloutConfig,
    SFTConfig,
    TinyModelConfig,
)
from embrl.errors import ConfigError
from embrl.filenames import under

__all__ = [
    "CHECKS", "CHOICES", "RANGES", "CheckpointConfig", "ConfigError", "DataConfig", "EmbrlConfig", "EvalConfig", "FilterConfig",
    "LearnerConfig", "LoggingConfig", "MockEngineConfig", "ModelConfig", "OnlineConfig", "RFTConfig", "Range", "ReferenceConfig",
    "ResourcesConfig", "RewardConfig", "RolloutConfig", "SFTConfig", "Section", "TinyModelConfig", "check_choices", "check_keys",
    "check_lora_zero", "check_ranges", "load_config", "numeric_keys", "parse_overrides", "sections", "to_dict", "to_yaml", "under",
    "validate", "value_at", "with_overrides",
]
