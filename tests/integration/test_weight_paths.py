"""Every weight-sync transport is the GPU code with the device swapped: the broadcast path (NCCL on GPUs) over a gloo
group, the IPC path (CUDA IPC) over shared memory, both from two ZeRO-3 ranks; engines prove what they received
(fingerprints) after each sync. Colocated engines with sleep mode sleep before the learner's passes and wake for the
update, then for generation."""

import pytest
import ray

from actors.driver import RFTDriver
from tests.integration.conftest import mock_cfg

pytestmark = [pytest.mark.ray, pytest.mark.slow]


class RecordingDriver(RFTDriver):
    """Records what every sync delivered (the driver already raises when an engine's fingerprint differs)."""

    def sync_weights(self):
        held = super().sync_weights()
        self.synced = getattr(self, "synced", []) + [held]
        return held


def assert_sleep_order(calls, steps):
    """Per step: sleep, wake the weights, take the update, wake the KV cache; generation only while fully awake (a step
    served from the buffer, or an engine that got no micro-batch, generates nothing in between)."""
    assert [c for c in calls if c != "generate"] == ["sleep", "wake:weights", "update", "wake:kv_cache"] * steps, calls
    awake = True
    for c in calls:
        if c == "generate":
            assert awake, calls
        awake = {"sleep": False, "wake:kv_cache": True}.get(c, awake)


def _run(tmp, shared, *extra):
    d = RecordingDriver(mock_cfg(tmp, shared, "rft.max_steps=2", "filter.enabled=false", "rollout.num_engines=2", *extra))
    d.start()
    try:
        d.run()
        return {"synced": d.synced, "history": d.history, "path": d.sync.path,
                "learner": d.learner.collective("checksum", True),  # collective: ZeRO-3 gathers on every rank
                "engines": ray.get([e.weights_checksum.remote() for e in d.engines]),
                "fingerprint": d.learner.collective("trainable_fingerprint"),
                "calls": ray.get([e.call_log.remote() for e in d.engines])}
    finally:
        d.shutdown()


@pytest.mark.parametrize("path", ["nccl", "ipc"])
def test_zero3_ranks_deliver_full_weights_by_broadcast_and_ipc(ray_cluster, shared_models, tmp_path, path):
    extra = ["learner.backend=deepspeed", "learner.zero_stage=3", "learner.num_gpus_per_node=2", f"rollout.sync_backend={path}"]
    if path == "ipc":
        extra.append("resources.colocate_all=true")
    s = _run(tmp_path, shared_models, *extra)
    assert s["path"] == path
    assert len(s["synced"]) == 2 and all(v == step + 1 for step, held in enumerate(s["synced"]) for v, _ in held)
    fps = {fp for held in s["synced"] for _, fp in held}
    assert len(fps) == 2  # one fingerprint per version, the same on both engines, and it moved with training
    assert s["synced"][-1][0][1] == s["fingerprint"]  # what the engines received is what the learner holds now
    assert set(s["engines"]) == {s["learner"]}  # and the tensors they keep are the learner's, bit for bit
    assert all(c.count("update") == 2 for c in s["calls"])


def test_colocated_engines_sleep_for_the_learner_and_wake_for_the_update(ray_cluster, shared_models, tmp_path):
    s = _run(tmp_path, shared_models, "resources.colocate_all=true", "rollout.enable_sleep=true", "learner.num_gpus_per_node=2",
             "rollout.sync_backend=ipc")
    for calls in s["calls"]:
        assert_sleep_order(calls, steps=2)


def test_sleep_is_not_used_without_colocation(ray_cluster, shared_models, tmp_path):
    s = _run(tmp_path, shared_models, "rollout.enable_sleep=true", "rollout.sync_backend=nccl")
    assert all("sleep" not in c and c.count("update") == 2 for c in s["calls"])
