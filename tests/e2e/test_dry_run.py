"""`embrl dry-run` end to end, as a user runs it: fresh model and dataset, local Ray, TensorBoard and a checkpoint."""

import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def test_dry_run_end_to_end(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from transformers import Qwen2_5_VLForConditionalGeneration

    from embrl.metrics import PAPER_TAGS

    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", DS_ACCELERATOR="cpu")
    p = subprocess.run([sys.executable, "-m", "launch.cli", "dry-run", f"model.path={tmp_path}/model", f"data.dataset_dir={tmp_path}/data",
                        f"logging.output_dir={tmp_path}/run", "rft.max_steps=2", "checkpoint.save_steps=2"],
                       cwd=ROOT, capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "time per phase (s): generate" in p.stdout and "dry run finished" in p.stdout
    tb_dir = os.path.join(tmp_path, "run", "tensorboard")
    acc = EventAccumulator(tb_dir)
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert set(PAPER_TAGS) <= tags
    assert [e.step for e in acc.Scalars("train/reward")] == [1, 2]
    ck = os.path.join(tmp_path, "run", "checkpoints", "step_000002", "model")
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(ck)
    assert model.config.model_type == "qwen2_5_vl"
    from embrl.models.processor import load_processor

    load_processor(ck)  # tokenizer + image processor travel with the checkpoint


def test_config_error_stops_before_any_actor(tmp_path):
    p = subprocess.run([sys.executable, "-m", "launch.cli", "dry-run", "filter.lowr=0.3", f"logging.output_dir={tmp_path}/run"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "filter.lower" in p.stderr
    assert not os.path.exists(tmp_path / "run")
