"""Surviving failures: an engine killed mid-round, and SIGTERM (what `ray job stop` sends)."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import ray

from actors.driver import RFTDriver
from tests.conftest import CONFIGS, ROOT
from tests.integration.conftest import mock_cfg

pytestmark = [pytest.mark.ray]


@pytest.mark.parametrize("sync,extra", [("object_store", ()), ("nccl", ()), ("object_store", ("experimental.stream=true",))],
                         ids=["object_store", "nccl", "stream"])
def test_engine_killed_mid_round_is_replaced_and_accounting_is_exact(ray_cluster, shared_models, tmp_path, sync, extra):
    """On the broadcast path the dead engine's workers were members of the weight group: every member joins a new
    one at the next sync (with the old group the broadcast would wait for a dead receiver). With the stream an engine
    holds two calls: both fail with its death, and it is replaced once."""
    cfg = mock_cfg(tmp_path, shared_models, "rft.max_steps=3", "rollout.mock.latency_base_s=0.3", "filter.lower=0.25", "filter.upper=0.75",
                   f"rollout.sync_backend={sync}", *extra)
    d = RFTDriver(cfg)
    d.start()
    killed = []

    def kill_later():
        time.sleep(1.0)
        victim = d.engines[0]
        ray.kill(victim)
        killed.append(victim)

    t = threading.Thread(target=kill_later)
    t.start()
    try:
        s = d.run()
        t.join()
        c = s["counters"]
        assert killed and c["engines_replaced"] == 1 and s["steps"] == 3
        assert c["prompts_sent"] == c["groups_generated"] == c["groups_scored"]  # nothing lost, nothing counted twice
        leftover = ray.get(d.buffer.num_samples.remote()) // cfg.rollout.n_samples_per_prompt
        assert c["groups_kept"] == c["groups_trained"] + leftover
        assert c["samples_trained"] == 4 * c["groups_trained"] == 3 * 16
        assert d.engines[0] is not killed[0] and ray.get(d.engines[0].version.remote()) == 3
        learner = d.learner.collective("checksum", True)
        assert set(ray.get([e.weights_checksum.remote() for e in d.engines])) == {learner}
    finally:
        d.shutdown()


@pytest.mark.slow
def test_sigterm_writes_a_final_checkpoint_and_exits_cleanly(shared_models, tmp_path):
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", DS_ACCELERATOR="cpu")
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "launch.cli", "train", "--config", os.path.join(CONFIGS, "test_cpu.yaml"),
                             f"model.path={shared_models}/tiny-text", f"data.dataset_dir={shared_models}/rft-text", f"logging.output_dir={out}",
                             "rft.max_steps=200", "checkpoint.save_steps=1000", "rollout.mock.latency_base_s=0.05", "filter.enabled=false"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and not (metrics.exists() and metrics.read_text().strip()):
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    t0 = time.time()
    rc = proc.wait(timeout=120)
    assert rc == 0 and time.time() - t0 < 60
    steps = [json.loads(x)["step"] for x in metrics.read_text().splitlines()]
    ck = out / "checkpoints" / f"step_{steps[-1]:06d}"
    assert steps[-1] < 200 and (ck / "COMPLETE").exists()


@pytest.mark.slow
def test_a_lost_learner_rank_stops_the_run_naming_it_instead_of_hanging(ray_cluster, shared_models, tmp_path):
    from actors.learner_group import LearnerLost

    d = RFTDriver(mock_cfg(tmp_path, shared_models, "rft.max_steps=3", "learner.num_gpus_per_node=2", "filter.enabled=false"))
    d.start()
    try:
        assert [d.learner.node_of(r) for r in (0, 1)] == ["127.0.0.1", "127.0.0.1"]
        ray.kill(d.learner.ranks[1])
        t = time.time()
        # rank 0 waits in the gradient all-reduce for a peer that is gone; the group fails on rank 1's error at once
        with pytest.raises(LearnerLost, match=r"learner rank 1 \(node 127\.0\.0\.1\) died: .*checkpoint\.resume=auto"):
            d.run()
        assert time.time() - t < 60 and d.step == 0
    finally:
        d.shutdown()
