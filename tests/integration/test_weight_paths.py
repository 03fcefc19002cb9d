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
    """At the start: asleep while the learner loads, then awake. Per step: sleep, wake the weights, take the update,
    wake the KV cache; generation only while fully awake (a step served from the buffer, or an engine that got no
    micro-batch, generates nothing in between)."""
    start = ["sleep", "wake:weights", "wake:kv_cache"]
    assert [c for c in calls if c != "generate"] == start + ["sleep", "wake:weights", "update", "wake:kv_cache"] * steps, calls
    awake = True
    for c in calls:
        if c == "generate":
            assert awake, calls
        awake = {"sleep": False, "wake:kv_cache": True}.get(c, awake)


def _count_live_exports(rank_actor):
    """In the rank's process: how many IPC buckets are alive at once, at most."""
    def install(self):
        from embrl.learner import weight_sync

        cls = weight_sync.IpcExport
        self.live, self.most_live = 0, 0

        class Counted(cls):
            def __init__(inner, *a, **k):
                super().__init__(*a, **k)
                inner.counted = True
                self.live += 1
                self.most_live = max(self.most_live, self.live)

            def release(inner):
                if getattr(inner, "counted", False):
                    inner.counted = False
                    self.live -= 1
                super().release()

        weight_sync.IpcExport = Counted
    return rank_actor.__ray_call__.remote(install)


def _run(tmp, shared, *extra):
    d = RecordingDriver(mock_cfg(tmp, shared, "rft.max_steps=2", "filter.enabled=false", "rollout.num_engines=2", *extra))
    d.start()
    try:
        ray.get([_count_live_exports(r) for r in d.learner.ranks])
        d.run()
        return {"synced": d.synced, "history": d.history, "path": d.sync.path,
                "learner": d.learner.collective("checksum", True),  # collective: ZeRO-3 gathers on every rank
                "engines": ray.get([e.weights_checksum.remote() for e in d.engines]),
                # in the form the path reports it: the IPC path's is its buckets' combined
                "fingerprint": d.learner.collective("trainable_fingerprint", d.sync.path == "ipc"),
                "ipc_plan": dict(d.sync.ipc_plan),
                "live_exports": ray.get([r.__ray_call__.remote(lambda self: (self.most_live, self.live)) for r in d.learner.ranks]),
                "calls": ray.get([e.call_log.remote() for e in d.engines]),
                "timed": ray.get([e.timed_log.remote() for e in d.engines]),
                "states": ray.get([r.trainable_state.remote(True) for r in d.learner.ranks]),
                "first_state": d.learner.collective("trainable_state"),
                "loads": ray.get([r.load_started_at.remote() for r in d.learner.ranks]),
                "emptied": list(d.sync.emptied)}
    finally:
        d.shutdown()


@pytest.mark.parametrize("path", ["nccl", "ipc", "object_store"])
def test_zero3_ranks_deliver_full_weights_by_broadcast_and_ipc(ray_cluster, shared_models, tmp_path, path):
    extra = ["learner.backend=deepspeed", "learner.zero_stage=3", "learner.num_gpus_per_node=2", f"rollout.sync_backend={path}"]
    if path == "ipc":  # buckets of whole layers (issue 45 item 4): [embedding 1 MiB], [layer 0, layer 1, norm] of 2.1 MiB
        extra += ["resources.colocate_all=true", "rollout.ipc_bucket_mib=1.2"]
    s = _run(tmp_path, shared_models, *extra)
    assert s["path"] == path
    assert len(s["synced"]) == 2 and all(v == step + 1 for step, held in enumerate(s["synced"]) for v, _ in held)
    fps = {fp for held in s["synced"] for _, fp in held}
    assert len(fps) == 2  # one fingerprint per version, the same on both engines, and it moved with training
    assert s["synced"][-1][0][1] == s["fingerprint"]  # what the engines received is what the learner holds now
    assert set(s["engines"]) == {s["learner"]}  # and the tensors they keep are the learner's, bit for bit
    assert all(c.count("update") == 2 for c in s["calls"])
    if path == "ipc":  # one bucket's buffer at a time, never a copy of every weight
        assert s["ipc_plan"]["buckets"] == 2 and s["ipc_plan"]["largest_bytes"] < 1.2 * 2 ** 20 < s["ipc_plan"]["total_bytes"]
        assert s["live_exports"] == [(1, 0), (1, 0)]  # each rank: one bucket alive at most, none after the syncs
    if path == "object_store":  # every rank gathered, only rank 0 sent its copy to the driver (issue 45 item 4)
        assert [x is None for x in s["states"]] == [False, True] and set(s["states"][0]) == set(s["first_state"])


def test_colocated_engines_sleep_for_the_learner_and_wake_for_the_update(ray_cluster, shared_models, tmp_path):
    s = _run(tmp_path, shared_models, "resources.colocate_all=true", "rollout.enable_sleep=true", "learner.num_gpus_per_node=2",
             "rollout.sync_backend=ipc")
    for calls in s["calls"]:
        assert_sleep_order(calls, steps=2)
    # the learner's cached memory went back to the device before every wake-up (issue 45 item 4): at start-up, and in
    # each step before the weights wake and again (the last IPC bucket) before the KV cache does
    assert len(s["emptied"]) == 5
    for log in s["timed"]:
        wakes = [t for e, t in log if e.startswith("wake:")]
        wakes = wakes[:1] + wakes[2:]  # start-up wakes both at once, after one emptying
        assert len(wakes) == 5 and all(x <= w for x, w in zip(s["emptied"], wakes)), (s["emptied"], wakes)
        assert all(w <= x for w, x in zip(wakes, s["emptied"][1:])), (s["emptied"], wakes)


def test_colocated_learner_loads_after_the_engines_have_sized_their_memory(ray_cluster, shared_models, tmp_path):
    """Issue 45 item 3: an engine sizes its KV cache from the GPU's free memory while it starts, so the colocated
    learner ranks may only start loading once every engine is up and asleep; without sleep mode, once every engine is
    up. The engines' and ranks' own clocks (one machine) order the events."""
    for extra, last in ((("rollout.enable_sleep=true",), "sleep"), ((), "loaded")):
        s = _run(tmp_path / last, shared_models, "resources.colocate_all=true", "learner.num_gpus_per_node=2",
                 "rollout.sync_backend=ipc", *extra)
        # every engine's `last` event comes before the first rank starts loading
        assert len(s["loads"]) == 2 and all(any(e == last and t <= min(s["loads"]) for e, t in log) for log in s["timed"]), \
            (s["timed"], s["loads"])
        if last == "sleep":
            for log in s["timed"]:  # awake again, and only then generating
                names = [e for e, _ in log]
                assert names[:4] == ["loaded", "sleep", "wake:weights", "wake:kv_cache"] and names[4] == "generate", names


def test_sleep_is_not_used_without_colocation(ray_cluster, shared_models, tmp_path):
    s = _run(tmp_path, shared_models, "rollout.enable_sleep=true", "rollout.sync_backend=nccl")
    assert all("sleep" not in c and c.count("update") == 2 for c in s["calls"])


@ray.remote(num_cpus=0)
class _Side:
    """One side of a transfer: answers, raises, or waits in a "broadcast" that never completes (NCCL's, untimed)."""

    def run(self, how: str, seconds: float = 0.0):
        import time

        if how == "hang":
            time.sleep(3600)
        time.sleep(seconds)
        if how == "fail":
            raise KeyError("There is no module or parameter named 'nope'")
        return how


def test_a_failing_side_fails_the_transfer_at_once_and_a_hung_one_within_the_bound(ray_cluster):
    """Before, the driver waited for learner rank 0's broadcast, which waits forever on NCCL for an engine whose
    load raised; now the engine's own error ends the sync, and a sync that hangs ends at rollout.sync_timeout_s."""
    import time

    from actors.weight_sync import WeightSyncTimeout, bounded_transfer

    sides, fresh = [_Side.remote() for _ in range(3)], []
    try:
        seen = []
        t = time.time()
        with pytest.raises(ray.exceptions.RayTaskError, match="named 'nope'"):
            bounded_transfer({"learner rank 0": sides[0].run.remote("hang"), "rollout engine 0": sides[1].run.remote("ok"),
                              "rollout engine 1": sides[2].run.remote("fail", 0.2)}, 60, "nccl", seen.append)
        assert time.time() - t < 20 and seen == ["rollout engine 1"]
        fresh += [_Side.remote() for _ in range(2)]
        t = time.time()
        with pytest.raises(WeightSyncTimeout, match=r"weight sync \(nccl\) did not finish within 1.5 s \('rollout.sync_timeout_s'\): "
                                                    r"still waiting for learner rank 0$"):
            bounded_transfer({"learner rank 0": fresh[0].run.remote("hang"), "rollout engine 0": fresh[1].run.remote("ok")}, 1.5, "nccl")
        assert time.time() - t < 15
        assert bounded_transfer({"a": fresh[1].run.remote("ok", 0.1)}, 30, "ipc") == {"a": "ok"}
    finally:
        for a in sides + fresh:
            ray.kill(a)


def _record_gathers(rank_actor):
    """Wraps deepspeed.zero.GatheredParameters in the rank's process: every gather's parameter count is recorded."""
    def install(self):
        import deepspeed

        real = deepspeed.zero.GatheredParameters
        self.gathers = []

        def recording(params, *a, **k):
            params = list(params) if not hasattr(params, "ds_id") else [params]
            self.gathers.append(tuple(p.ds_id for p in params))
            return real(params, *a, **k)

        deepspeed.zero.GatheredParameters = recording
    return rank_actor.__ray_call__.remote(install)


def test_zero3_ranks_gather_one_parameter_at_a_time_and_one_rank_keeps_the_state(ray_cluster, shared_models, tmp_path):
    """Issue 45 item 4: the object-store sync, its checksums and the checkpoint's model gathered every parameter on
    every GPU at once (16.6 GB at 7B) and every rank kept a host copy of the state (8 per node); now each walks the
    parameters one gather at a time and only rank 0 keeps what it copies. Two ZeRO-3 ranks over gloo, a checkpoint
    in the run."""
    from safetensors.torch import load_file

    d = RecordingDriver(mock_cfg(tmp_path, shared_models, "rft.max_steps=2", "filter.enabled=false", "rollout.num_engines=2",
                                 "learner.backend=deepspeed", "learner.zero_stage=3", "learner.num_gpus_per_node=2",
                                 "rollout.sync_backend=object_store", "checkpoint.save_steps=2"))
    d.start()
    try:
        ray.get([_record_gathers(r) for r in d.learner.ranks])
        d.run()
        gathers = ray.get([r.__ray_call__.remote(lambda self: list(self.gathers)) for r in d.learner.ranks])
        n_params = ray.get(d.learner.ranks[0].__ray_call__.remote(lambda self: len(list(self.learner.model.parameters()))))
        assert all(g and max(map(len, g)) == 1 for g in gathers), [max(map(len, g or [()])) for g in gathers]  # one at once
        assert gathers[0] == gathers[1]  # the same parameters in the same order on both ranks
        assert len(gathers[0]) > 2 * n_params  # two syncs' states and checksums, a checkpoint: each parameter every time
        kept = ray.get([r.__ray_call__.remote(lambda self: len(self.learner.trainable_state(self.learner.rank == 0)))
                        for r in d.learner.ranks])
        learner = d.learner.collective("checksum", False)
    finally:
        d.shutdown()
    assert kept[0] > 0 and kept[1] == 0
    import glob
    import os

    saved = sorted(glob.glob(os.path.join(str(tmp_path), "**", "model", "model.safetensors"), recursive=True))
    assert saved
    from embrl.samples import tensor_checksum

    state = load_file(saved[-1])
    assert tensor_checksum(state) == learner  # the full weights, gathered (the tiny model ties its head to the embedding)
