"""Every numeric config key has a range, checked before anything starts; a bad value names its key."""

import os
import subprocess
import sys

import pytest

from embrl.config import RANGES, ConfigError, load_config, numeric_keys
from launch import repro_config
from launch.cli import main
from tests.conftest import CONFIGS, ROOT

BAD = [
    ("learner.learning_rate", "-1e-6"), ("learner.learning_rate", "nan"), ("learner.learning_rate", "inf"),
    ("sft.learning_rate", "-0.1"), ("sft.learning_rate", "nan"), ("repro.warmup_learning_rate", "-1"),
    ("rollout.temperature", "nan"), ("rollout.temperature", "inf"), ("rollout.temperature", "-0.5"),
    ("eval.temperature", "nan"), ("rollout.top_p", "0"), ("rollout.top_p", "nan"), ("rollout.top_k", "-2"),
    ("reward.format_weights", "[0.25,0.125,nan]"), ("reward.format_weights", "[inf,0,0]"),
    ("reward.format_weights", "[0.6,0,0]"), ("reward.format_weights", "[0.25,0.25,0.25]"),
    ("reward.single_step_penalty", "-1"), ("reward.single_step_penalty", "nan"),
    ("learner.max_norm", "-1"), ("learner.max_norm", "nan"),
    ("learner.adam_betas", "[1.0,0.95]"), ("learner.adam_betas", "[0.9,-0.1]"), ("learner.adam_betas", "[0.9,nan]"),
    ("learner.adam_betas", "[0.9]"),
    ("learner.weight_decay", "-0.01"), ("learner.lr_warmup_ratio", "1.0"),
    ("eval.max_new_tokens", "0"), ("eval.max_episodes", "0"), ("eval.max_invalid_actions", "-1"),
    ("sft.num_train_epochs", "-1"), ("repro.warmup_epochs", "-1"), ("sft.num_train_epochs", "nan"),
    ("sft.eval_fraction", "1.5"), ("sft.warmup_ratio", "2"), ("rollout.gpu_memory_utilization", "1.5"),
    ("rollout.mock.accuracy", "1.5"), ("rollout.mock.format_error_rate", "-0.1"), ("rollout.mock.straggler_prob", "2"),
    ("filter.lower", "nan"), ("filter.upper", "inf"), ("rft.eps_clip_high", "nan"), ("rft.init_kl_coef", "-0.1"),
    ("rft.tis_cap", "0"), ("rft.max_staleness", "-1"), ("rft.max_steps", "0"), ("data.max_samples", "0"),
    ("data.seed", "-1"), ("rollout.seed", "-5"), ("repro.seeds", "[0,-1]"), ("model.image_min_pixels", "0"),
    ("model.image_min_pixels", "99999999"), ("model.tiny.hidden_size", "0"), ("resources.placement_timeout_s", "0"),
    ("resources.actor_num_cpus", "0"), ("checkpoint.max_keep", "-1"), ("sft.zero_stage", "4"), ("learner.zero_stage", "-1"),
    # lengths and sizes that would reach an allocator before any check of the model's context
    ("rollout.generate_max_len", "100000000000000000000"), ("data.prompt_max_len", "2000000"), ("sft.cutoff_len", "1e12"),
    ("eval.max_new_tokens", "99999999"), ("rollout.max_model_len", "4194304"), ("resources.num_cpus", "1000000000"),
    ("model.tiny.hidden_size", "1000000"), ("model.tiny.vocab_size", "100000000"), ("model.tiny.num_hidden_layers", "100000"),
]


def test_every_numeric_key_has_a_range():
    keys = numeric_keys()
    assert len(keys) > 90
    assert set(keys) == set(RANGES), (set(keys) - set(RANGES), set(RANGES) - set(keys))
    # the repro's own section (launch/repro_config.py) brings the ranges of its keys
    keys, ranges = numeric_keys(repro_config.ReproRunConfig), {**RANGES, **repro_config.RANGES}
    assert set(keys) == set(ranges) and all(k.startswith("repro.") for k in repro_config.RANGES), (set(keys) ^ set(ranges))


@pytest.mark.parametrize("key, value", BAD)
def test_bad_numeric_value_names_its_key(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        repro_config.load_repro_config(None, [f"{key}={value}"])


@pytest.mark.parametrize("key, value", [("learner.learning_rate", "nan"), ("reward.single_step_penalty", "-1"),
                                        ("eval.max_new_tokens", "0"), ("learner.adam_betas", "[1.0,0.95]")])
def test_cli_exits_2_naming_the_key(key, value, capsys):
    assert main(["config", "show", f"{key}={value}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and key in err and "Traceback" not in err


@pytest.mark.parametrize("key, value", [("learner.learning_rate", "0"), ("rollout.top_k", "-1"), ("rollout.temperature", "0"),
                                        ("reward.format_weights", "[0,0,0]"), ("reward.format_weights", "[0.125,0.125,0.25]"),
                                        ("reward.single_step_penalty", "0.25"), ("learner.adam_betas", "[0,0.999]"),
                                        ("sft.num_train_epochs", "0"), ("eval.max_episodes", "null"), ("filter.upper", "1")])
def test_edges_of_the_ranges_are_accepted(key, value):
    load_config(None, [f"{key}={value}"])


def test_interpolation_to_a_missing_key_is_a_config_error(capsys):
    with pytest.raises(ConfigError, match=r"model\.path"):
        load_config(None, ["model.path=${nope}"])
    assert main(["config", "show", "model.path=${nope}"]) == 2
    assert "model.path" in capsys.readouterr().err
    assert load_config(None, ["model.path=${data.src}"]).model.path == load_config(None).data.src


def test_train_with_a_bad_value_stops_before_anything_starts(tmp_path):
    # no Ray and no model: the config is refused first
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    p = subprocess.run([sys.executable, "-m", "launch.cli", "train", "--config", os.path.join(CONFIGS, "dry_run.yaml"),
                        f"model.path={tmp_path}/m", f"logging.output_dir={tmp_path}/run", "learner.learning_rate=nan"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "learner.learning_rate" in p.stderr and "Traceback" not in p.stderr
    assert not os.path.exists(tmp_path / "m") and not os.path.exists(tmp_path / "run")


def test_attn_implementation_is_one_of_the_three_kernels_embrl_loads():
    with pytest.raises(ConfigError, match="'model.attn_implementation'.*eager.*sdpa.*flash_attention_2"):
        load_config(None, ["model.attn_implementation=kernels-community/flash-attn"])
    assert load_config(None, ["model.attn_implementation=eager"]).model.attn_implementation == "eager"


def test_prompt_and_response_must_fit_the_models_context(tmp_path):
    import json

    from embrl.models.context import check_inputs

    (tmp_path / "config.json").write_text(json.dumps({"text_config": {"max_position_embeddings": 4096}}))
    ok = load_config(None, [f"model.path={tmp_path}", "data.prompt_max_len=3000", "rollout.generate_max_len=1096"])
    check_inputs(ok)
    with pytest.raises(ConfigError, match=r"'data.prompt_max_len' \(3000\) \+ 'rollout.generate_max_len' \(1097\) = 4097 .* \(4096 positions\)"):
        check_inputs(load_config(None, [f"model.path={tmp_path}", "data.prompt_max_len=3000", "rollout.generate_max_len=1097"]))
    with pytest.raises(ConfigError, match="'rollout.max_model_len' \\(8192\\) exceeds"):
        check_inputs(load_config(None, [f"model.path={tmp_path}", "data.prompt_max_len=10", "rollout.generate_max_len=10",
                                        "rollout.max_model_len=8192"]))


def test_dry_run_past_the_tiny_models_context_exits_2_before_anything_starts(tmp_path, capsys):
    rc = main(["dry-run", "rollout.generate_max_len=9000", f"logging.output_dir={tmp_path}/run", f"model.path={tmp_path}/m"])
    err = capsys.readouterr().err
    assert rc == 2 and "exceed the context of the model" in err and "8192 positions" in err
    assert not os.path.exists(tmp_path / "m") and not os.path.exists(tmp_path / "run")
