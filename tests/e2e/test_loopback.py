"""A local run started from the CLI listens on loopback only, without RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER set."""

import os
import subprocess
import sys
import time

import pytest

from tests.conftest import ROOT, SUBSET_TRAIN
from tests.listening import LOOPBACK, descendants, listening

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def test_train_from_the_cli_listens_on_loopback_only(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "RAY_ADDRESS")}
    env["DS_ACCELERATOR"] = "cpu"
    # two gloo learner ranks: rank 0's TCPStore listens too
    cmd = [sys.executable, "-m", "launch.cli", "train", "--config", os.path.join(ROOT, "configs", "test_cpu.yaml"),
           f"model.path={tmp_path}/model", f"data.dataset_dir={tmp_path}/data", f"logging.output_dir={tmp_path}/run",
           f"data.src={SUBSET_TRAIN}", "data.max_samples=32", "learner.num_gpus_per_node=2", "rft.max_steps=2",
           "model.tiny.tokenizer_corpus_trajectories=50"]
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = {}
    t0 = time.time()
    try:
        while p.poll() is None and time.time() - t0 < 400:
            for addr, port, pid, comm in listening(descendants(p.pid)):
                seen[(addr, port)] = comm
            time.sleep(0.3)
    finally:
        if p.poll() is None:
            p.kill()
        out = p.communicate()[0]
    assert p.returncode == 0, out[-3000:]
    names = set(seen.values())
    assert any("gcs_server" in n for n in names) and any("raylet" in n for n in names), seen
    assert len(seen) >= 5, seen
    exposed = {k: v for k, v in seen.items() if k[0] not in LOOPBACK}
    assert not exposed, f"listening beyond loopback: {exposed}"
