"""`embrl sft` writes an HF checkpoint that `embrl train` takes as its policy."""

import json
import os
import subprocess
import sys

import pytest
import ray

from actors.driver import RFTDriver
from tests.conftest import CONFIGS, ROOT, SUBSET_TRAIN
from tests.integration.conftest import mock_cfg

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def test_sft_checkpoint_starts_an_rft_run(ray_cluster, tmp_path):
    def cli(*args):
        p = subprocess.run([sys.executable, "-m", "launch.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
        return p.stdout

    cli("model", "tiny", "--kind", "qwen2_5_vl", "--out", str(tmp_path / "base"))
    cli("data", "sft-expert", "--src", SUBSET_TRAIN, "--out", str(tmp_path / "sft_rows"))
    out = cli("sft", "--config", os.path.join(CONFIGS, "sft_dry_run.yaml"), f"model.path={tmp_path}/base", f"sft.dataset={tmp_path}/sft_rows",
              f"sft.output_dir={tmp_path}/sft", "sft.max_samples=4", "sft.num_train_epochs=1", "sft.eval_fraction=0.0")
    res = json.loads(out[out.index("{"):])
    assert res["steps"] == 1 and os.path.isdir(res["model"])
    cfg = mock_cfg(tmp_path, str(tmp_path), f"model.path={res['model']}", "model.kind=qwen2_5_vl", "model.build_tiny_if_missing=false",
                   f"data.dataset_dir={tmp_path}/rft", "rft.max_steps=1", "filter.enabled=false")
    d = RFTDriver(cfg)
    d.start()
    try:
        summary = d.run()
        assert summary["steps"] == 1
        assert ray.get(d.engines[0].version.remote()) == 1
    finally:
        d.shutdown()
