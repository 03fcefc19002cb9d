"""A wrong model.path fails; a random model is built only where a preset asks for one, into an empty place."""

import os

import pytest

from embrl.config import load_config
from embrl.models.tiny import ensure_model
from launch.repro_config import load_repro_config
from tests.conftest import CONFIGS


def test_default_does_not_build_a_random_model(tmp_path):
    path = tmp_path / "my-real-model-typo"
    cfg = load_config(None, [f"model.path={path}"])
    assert cfg.model.build_tiny_if_missing is False
    with pytest.raises(FileNotFoundError, match="model.path.*my-real-model-typo.*embrl model tiny"):
        ensure_model(cfg)
    assert not path.exists()


@pytest.mark.parametrize("preset, builds", [("dry_run.yaml", True), ("sft_dry_run.yaml", True), ("test_cpu.yaml", True),
                                            ("rft_paper.yaml", False), ("sft_paper.yaml", False), ("cpu_planner.yaml", False),
                                            ("repro_mini.yaml", False)])
def test_only_dry_run_and_test_presets_build_tiny_models(preset, builds):
    assert load_repro_config(os.path.join(CONFIGS, preset)).model.build_tiny_if_missing is builds


def test_a_directory_with_other_files_is_never_filled_with_a_random_model(tmp_path):
    d = tmp_path / "weights"
    d.mkdir()
    (d / "model.safetensors").write_bytes(b"user data")
    cfg = load_config(os.path.join(CONFIGS, "dry_run.yaml"), [f"model.path={d}"])
    with pytest.raises(FileNotFoundError, match="holds files but no HF model"):
        ensure_model(cfg)
    assert sorted(os.listdir(d)) == ["model.safetensors"] and (d / "model.safetensors").read_bytes() == b"user data"
