"""The weight-sync pieces on plain data: full ZeRO-3 shapes in the announcement, the fingerprint an engine returns is
of what it holds (a silent non-update is caught), and the driver's check stops on any mismatch."""

import pytest
import torch

from embrl.config import load_config
from embrl.learner.weight_sync import Fingerprint, check_synced, fingerprint, param_meta, receive_params
from embrl.models.tiny import build_tiny_model
from tests.conftest import SUBSET_TRAIN


def test_announced_shapes_are_the_full_ones_of_zero3_partitions():
    p = torch.nn.Parameter(torch.empty(0))
    p.ds_shape = torch.Size([4, 8])  # what DeepSpeed ZeRO-3 leaves on a partitioned parameter
    assert param_meta([("w", p)]) == [("w", "float32", (4, 8))]


def test_an_empty_announced_tensor_is_refused_before_any_transfer():
    with pytest.raises(ValueError, match="shape"):
        receive_params(None, [("w", "float32", (0,))], "cpu", lambda n, t: None)


def test_fingerprint_sees_an_update_an_empty_tensor_and_a_changed_dtype():
    a = torch.randn(1000, 100, generator=torch.Generator().manual_seed(0))
    b = a + 1e-6 * torch.randn(1000, 100)  # an optimizer step moves (nearly) every element a little
    assert fingerprint([("w", a)]) != fingerprint([("w", b)])
    assert fingerprint([("w", a)]) != fingerprint([("w", torch.empty(0))])
    assert fingerprint([("w", a)]) != fingerprint([("w", a.to(torch.bfloat16))])
    fp = Fingerprint()
    fp.update("w", a)
    assert fp.hexdigest() == fingerprint([("w", a)])


def test_fingerprint_of_an_embedding_sized_tensor_stays_in_bounds():
    # Qwen2.5-VL-7B's embedding (an expanded view, no memory): a float32 linspace to numel - 1 ended at numel
    big = torch.zeros(1).expand(152064 * 3584)
    assert fingerprint([("embed", big)]).startswith("1:")


def test_hf_engine_reports_what_it_holds_so_a_skipped_copy_is_caught(tmp_path):
    from embrl.rollout.hf import HFBackend

    d = str(tmp_path / "m")
    build_tiny_model("qwen2", d, load_config(None).model.tiny, SUBSET_TRAIN)
    eng = HFBackend(d, load_config(None, ["model.kind=qwen2"]).model)
    state = {n: p.detach() + 0.01 for n, p in eng.model.named_parameters()}
    want = fingerprint(state.items())
    assert eng.load_weights(state, 1) == want
    check_synced([(1, want)], 1, want, "object_store")
    newer = {n: t + 0.01 for n, t in state.items()}
    real = eng._load_named
    eng._load_named = lambda named: real(named[1:])  # a transport that drops a tensor without a word
    got = eng.load_weights(newer, 2)
    assert got != fingerprint(newer.items())
    with pytest.raises(RuntimeError, match=r"engines \[0\]"):
        check_synced([(2, got)], 2, fingerprint(newer.items()), "object_store")
    with pytest.raises(RuntimeError, match="hold"):
        check_synced([(1, want)], 2, want, "nccl")  # the right weights under an old version are a failure too
