"""The learner's data-parallel paths agree: plain torch on 1 rank, torch on 2 ranks (gloo all-reduce) and
DeepSpeed ZeRO-3 on 2 ranks (gloo) train the same round to the same numbers."""

import pytest
import ray

from actors.driver import RFTDriver
from tests.integration.conftest import mock_cfg

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def _history(tmp, shared, *extra):
    d = RFTDriver(mock_cfg(tmp, shared, "rft.max_steps=2", "filter.enabled=false", *extra))
    d.start()
    try:
        d.run()
        return d.history, ray.get([e.weights_checksum.remote() for e in d.engines])
    finally:
        d.shutdown()


def test_torch_ddp_and_zero3_match_single_rank(ray_cluster, shared_models, tmp_path):
    ref, _ = _history(tmp_path / "a", shared_models)
    ddp, _ = _history(tmp_path / "b", shared_models, "learner.num_gpus_per_node=2")
    z3, z3_engines = _history(tmp_path / "c", shared_models, "learner.backend=deepspeed", "learner.zero_stage=3", "learner.num_gpus_per_node=2")
    for other in (ddp, z3):
        for a, b in zip(ref, other):
            for k in ("train/grad_norm", "train/entropy", "train/reward", "train/accuracy_rewards_original"):
                assert (k in a) == (k in b) and a.get(k, 0.0) == pytest.approx(b.get(k, 0.0), rel=1e-4, abs=1e-6), k
    assert len(set(z3_engines)) == 1  # every engine got the same (gathered) weights
