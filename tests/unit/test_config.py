import os
import subprocess
import sys

import pytest

from embrl.config import ConfigError, load_config
from launch.inputs import check_inputs
from launch.repro_config import ReproRunConfig, load_repro_config
from tests.conftest import CONFIGS, ROOT

PAPER = os.path.join(CONFIGS, "rft_paper.yaml")
RELEASE = os.path.join(CONFIGS, "rft_paper_release.yaml")


def test_paper_preset_holds_table_4():
    c = load_config(PAPER)
    assert (c.rollout.num_engines, c.rollout.gpu_memory_utilization, c.rollout.n_samples_per_prompt) == (8, 0.65, 8)
    assert (c.rft.rollout_batch_size, c.rft.train_batch_size, c.rft.micro_train_batch_size) == (128, 128, 1)
    assert c.learner.learning_rate == 1e-6 and c.learner.zero_stage == 3 and c.rft.init_kl_coef == 0.0
    assert (c.filter.metric, c.filter.lower, c.filter.upper) == ("full_match_fraction", 0.1, 0.9)
    assert list(c.reward.format_weights) == [0.25, 0.125, 0.125] and c.reward.strip_code_fence


def test_release_preset_extends_paper_with_release_semantics():
    c = load_config(RELEASE)
    assert list(c.reward.format_weights) == [0.125, 0.125, 0.25]
    assert c.reward.strip_code_fence is False and c.reward.single_step_penalty == 0.25
    assert c.filter.metric == "mean_accuracy" and c.rollout.gpu_memory_utilization == 0.3
    assert c.resources.colocate_all and c.rollout.num_engines == 8  # inherited from the paper preset


def test_unknown_key_names_the_closest_valid_key():
    with pytest.raises(ConfigError, match=r"filter\.lowr.*did you mean 'filter\.lower'"):
        load_config(PAPER, ["filter.lowr=0.2"])


def test_batch_divisibility_names_both_keys():
    with pytest.raises(ConfigError) as e:
        load_config(PAPER, ["rft.train_batch_size=100", "rft.micro_train_batch_size=3"])
    assert "rft.train_batch_size" in str(e.value) and "rft.micro_train_batch_size" in str(e.value)


@pytest.mark.parametrize(
    "override, key",
    [
        (["rft.train_batch_size=abc"], "rft.train_batch_size"),
        (["filter.lower=0.95"], "filter.lower"),
        (["filter.upper=1.5"], "filter.upper"),
        (["rollout.backend=tgi"], "rollout.backend"),
        (["reward.accuracy_curve=cubic"], "reward.accuracy_curve"),
        (["reward.format_weights=[0.5,0.5]"], "reward.format_weights"),
        (["rollout.n_samples_per_prompt=1"], "rollout.n_samples_per_prompt"),
        (["resources.colocate_all=true", "rollout.num_engines=4"], "resources.colocate_all"),
        (["model.nosuch.deep=1"], "model.nosuch"),
        (["repro.models=[sft,sft_rtf]"], "repro.models"),
        (["repro.habitat_episodes_per_subset=3"], "repro.habitat_episodes_per_subset"),
    ],
)
def test_bad_values_name_their_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_repro_config(PAPER, override)


@pytest.mark.parametrize(
    "override, key, command",
    [
        (["reward.action_map=/no/such/map.json"], "reward.action_map", "train"),
        (["reward.action_map=configs/rft_paper.yaml"], "reward.action_map", "data alfred"),
        (["reward.reward_file=/no/such/reward.py"], "reward.reward_file", "score"),
        (["repro.sft_model=/no/such/sft"], "repro.sft_model", "repro"),
        (["repro.base_model=configs"], "repro.base_model", "repro"),
    ],
)
def test_bad_input_files_name_their_key_when_the_command_that_reads_them_starts(override, key, command):
    """The config checks read no file (any command loads this config); the command that reads the file names it."""
    cfg = load_repro_config(PAPER, override)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        check_inputs(cfg, command)


def test_other_commands_skip_the_repro_section():
    """A preset's `repro:` section and `repro.*` overrides are the repro's: the other commands drop them unread."""
    preset = os.path.join(CONFIGS, "cpu_planner.yaml")
    c = load_config(preset, ["repro.models=[nonsense]", "repro.nokey=1"], skip=tuple(ReproRunConfig.SECTIONS))
    assert not hasattr(c, "repro") and c.model.kind == "qwen2"
    with pytest.raises(ConfigError, match="unknown config key 'repro'"):
        load_config(preset)
    with pytest.raises(ConfigError, match=r"'repro\.models' must be"):
        load_repro_config(preset, ["repro.models=[nonsense]"])
    assert load_repro_config(preset).repro.out_dir == "runs/repro_planner"


def test_overrides_apply_after_the_preset():
    c = load_config(PAPER, ["filter.lower=0.2", "rollout.temperature=0.7"])
    assert c.filter.lower == 0.2 and c.rollout.temperature == 0.7


def test_missing_config_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(str(tmp_path / "nope.yaml"))


def _embrl(*args):
    return subprocess.run([sys.executable, "-m", "launch.cli", *args], cwd=ROOT, capture_output=True, text=True)


def test_cli_config_show_and_exit_code_2():
    ok = _embrl("config", "show", "--config", PAPER)
    assert ok.returncode == 0 and "num_engines: 8" in ok.stdout
    bad = _embrl("config", "show", "--config", PAPER, "filter.lowr=0.2")
    assert bad.returncode == 2 and "filter.lowr" in bad.stderr and "filter.lower" in bad.stderr
    bad = _embrl("config", "show", "--config", PAPER, "rft.train_batch_size=100", "rft.micro_train_batch_size=3")
    assert bad.returncode == 2 and "rft.micro_train_batch_size" in bad.stderr


def test_every_preset_validates():
    for name in os.listdir(CONFIGS):
        if name.endswith(".yaml"):
            load_repro_config(os.path.join(CONFIGS, name))
            load_config(os.path.join(CONFIGS, name), skip=tuple(ReproRunConfig.SECTIONS))


def test_the_command_that_reads_a_bad_file_exits_2_before_it_starts(tmp_path, capsys):
    """launch/inputs.py: a command checks the files it reads after loading its config and before anything is written
    or started; a command that does not read them (config show) is not stopped by them."""
    from launch.cli import main

    out = tmp_path / "rows"
    bad = ["data.protocol=embodiedbench", f"data.prompt_dir={tmp_path}"]  # no EmbodiedBench prompt files there
    assert main(["data", "sft-expert", "--src", os.path.join(ROOT, "data", "alfred", "alfred_subset_train.jsonl"), "--out", str(out), *bad]) == 2
    assert "'data.prompt_dir'" in capsys.readouterr().err and not out.exists()
    assert main(["eval", "eval.domain=eb_habitat", "eval.policy=expert", f"eval.out={tmp_path}/eval"]) == 2
    assert "eval.habitat_src" in capsys.readouterr().err and not (tmp_path / "eval").exists()
    assert main(["config", "show", "reward.action_map=/no/such/map.json", *bad]) == 0
