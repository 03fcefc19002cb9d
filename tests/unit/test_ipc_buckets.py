"""The IPC weight path in buckets of whole layers (issue 45 item 4): before, every learner rank cloned all its
trainable weights (15 GB at 7B) beside the engine's awake ones; now it holds one bucket at a time, and what the
engines load over the buckets is exactly the learner's weights."""

import pytest
import torch

from embrl.learner.buckets import layer_key, plan_buckets
from embrl.learner.weight_sync import (
    IpcExport,
    combine_fingerprints,
    fingerprint,
    meta_bytes,
    open_ipc,
    param_meta,
)
from embrl.learner.weight_sync import plan_buckets as plan_meta_buckets

MIB = 2 ** 20
# Qwen2.5-VL-7B's language model, one decoder layer's tensors and bytes (bf16) at its real shapes
H, KV, F, V = 3584, 512, 18944, 152064
LAYER = [("self_attn.q_proj.weight", H * H), ("self_attn.q_proj.bias", H), ("self_attn.k_proj.weight", KV * H),
         ("self_attn.k_proj.bias", KV), ("self_attn.v_proj.weight", KV * H), ("self_attn.v_proj.bias", KV),
         ("self_attn.o_proj.weight", H * H), ("mlp.gate_proj.weight", F * H), ("mlp.up_proj.weight", F * H),
         ("mlp.down_proj.weight", H * F), ("input_layernorm.weight", H), ("post_attention_layernorm.weight", H)]


def qwen7b_sizes():
    sizes = [("model.embed_tokens.weight", 2 * V * H)]
    for i in range(28):
        sizes += [(f"model.layers.{i}.{n}", 2 * k) for n, k in LAYER]
    return sizes + [("model.norm.weight", 2 * H), ("lm_head.weight", 2 * V * H)]


def test_nothing_to_send_is_one_empty_bucket():
    assert plan_buckets([], 1024) == [[]]


def test_layer_keys():
    assert layer_key("model.layers.12.mlp.up_proj.weight") == "model.layers.12"
    assert layer_key("visual.blocks.3.attn.qkv.bias") == "visual.blocks.3"
    assert layer_key("visual.merger.mlp.0.weight") == "visual.merger.mlp.0"
    assert layer_key("model.embed_tokens.weight") == "model.embed_tokens"
    assert layer_key("lm_head.weight") == "lm_head" and layer_key("w") == "w"


def test_buckets_at_7b_hold_whole_layers_and_about_the_bucket_size():
    sizes = qwen7b_sizes()
    buckets = plan_buckets(sizes, 1024 * MIB)
    assert sorted(i for b in buckets for i in b) == list(range(len(sizes)))  # everything, once
    assert [i for b in buckets for i in b] == list(range(len(sizes)))  # in the parameters' order
    for b in buckets:
        keys = [layer_key(sizes[i][0]) for i in b]
        assert all(keys.count(k) == sum(layer_key(n) == k for n, _ in sizes) for k in set(keys))  # no layer split
    nbytes = [sum(sizes[i][1] for i in b) for b in buckets]
    embed = 2 * V * H  # 1039 MiB: a layer over the bucket size is a bucket of its own
    assert nbytes[0] == embed and nbytes[-1] == embed and max(nbytes) == embed
    assert all(n <= 1024 * MIB for n in nbytes[1:-1])
    # 28 decoder layers of 445 MiB, two to a bucket (the norm rides with the last pair)
    assert len(buckets) == 2 + 14 and max(nbytes) / sum(nbytes) < 0.075  # the largest buffer: 7% of a full copy
    assert plan_buckets(sizes, 64 * 1024 * MIB) == [list(range(len(sizes)))]
    with pytest.raises(ValueError, match="rollout.ipc_bucket_mib"):
        plan_buckets(sizes, 0)


def _model_params():
    """32 KiB of embedding, three layers of 20.3 KiB (float32 and bfloat16), a norm; a layer's tensor out of order."""
    g = torch.Generator().manual_seed(0)
    named = [("model.embed_tokens.weight", torch.randn(128, 64, generator=g))]
    for i in range(3):
        named += [(f"model.layers.{i}.self_attn.q_proj.weight", torch.randn(64, 64, generator=g)),
                  (f"model.layers.{i}.self_attn.k_proj.weight", torch.randn(32, 64, generator=g).to(torch.bfloat16)),
                  (f"model.layers.{i}.input_layernorm.weight", torch.ones(64))]
    return named + [("model.norm.weight", torch.ones(64)), ("model.layers.0.empty", torch.zeros(0))]


def _sync(named, bucket_bytes, load):
    """The learner's and the engine's side of one sync, bucket by bucket as actors/weight_sync.py drives it; returns
    (the learner's combined fingerprint, the engine's, the largest shared block alive at once)."""
    meta = param_meta(named)
    sent, read, largest = [], [], 0
    for b in plan_meta_buckets(meta, bucket_bytes):
        layout = [meta[i] for i in b]
        only = {m[0] for m in layout}
        export = IpcExport(((n, t) for n, t in named if n in only), "cpu", layout)
        try:
            largest = max(largest, export._shm.size)
            sent.append(export.fingerprint.hexdigest())
            read.append(open_ipc(export.handles, load))
        finally:
            export.release()
    return combine_fingerprints(sent), combine_fingerprints(read), largest


def test_bucketed_sync_delivers_every_weight_holding_one_bucket_at_a_time():
    named = _model_params()
    total = sum(meta_bytes(m) for m in param_meta(named))
    got = {}
    want, read, largest = _sync(named, 48 * 1024, lambda nt: got.update((n, t.clone()) for n, t in nt))
    assert set(got) == {n for n, _ in named} and all(torch.equal(got[n], t) and got[n].dtype == t.dtype for n, t in named)
    assert want == read
    # [embedding], [layers 0 and 1], [layer 2, norm]: one bucket alive at a time (its block page-rounded), not a whole copy
    assert total / 2 > largest >= 2 * (64 * 64 * 4 + 32 * 64 * 2 + 64 * 4)
    one_want, one_read, one_largest = _sync(named, 10 ** 9, lambda nt: None)
    assert one_want == one_read == fingerprint(named) and one_largest >= total  # one bucket: the plain fingerprint
    assert want != one_want  # a bucketed sync's digest says how it was cut


def test_an_engine_that_missed_a_bucket_does_not_match():
    named = _model_params()
    meta = param_meta(named)
    buckets = plan_meta_buckets(meta, 48 * 1024)
    assert len(buckets) == 3
    fps = []
    for b in buckets:
        export = IpcExport(iter([named[i] for i in b]), "cpu", [meta[i] for i in b])
        fps.append(export.fingerprint.hexdigest())
        export.release()
    assert combine_fingerprints(fps) != combine_fingerprints(fps[:-1] + fps[:1])
    assert combine_fingerprints(fps) != combine_fingerprints(fps[:-1])


def test_a_bucket_that_does_not_match_its_plan_is_refused_and_freed():
    import os

    from embrl.learner import weight_sync

    named = _model_params()
    layout = param_meta(named[:2])
    before = (set(weight_sync._CREATED), set(os.listdir("/dev/shm")))

    def failing_gather():
        yield named[0]
        raise RuntimeError("the all-gather failed")

    with pytest.raises(RuntimeError, match=r"parameter 1 is model.layers.0.self_attn.k_proj.weight .* the plan has "
                                           r"model.layers.0.self_attn.q_proj.weight"):
        IpcExport(iter([named[0], named[2]]), "cpu", layout)
    with pytest.raises(RuntimeError, match="1 parameters arrived, the plan has 2"):
        IpcExport(iter(named[:1]), "cpu", layout)
    with pytest.raises(RuntimeError, match="the all-gather failed"):
        IpcExport(failing_gather(), "cpu", layout)
    assert (set(weight_sync._CREATED), set(os.listdir("/dev/shm"))) == before  # no block left behind


def test_a_checksum_streamed_in_name_order_equals_the_dicts():
    """The learner's checksums walk ZeRO-3 parameters one gather at a time, sorted by name; the engines' take a dict."""
    from embrl.samples import sorted_checksum, tensor_checksum

    named = _model_params()
    want = tensor_checksum(dict(named))
    assert sorted_checksum(iter(sorted(named, key=lambda x: x[0]))) == want
    assert sorted_checksum(iter(sorted(named[1:], key=lambda x: x[0]))) != want
    with pytest.raises(ValueError, match="arrived after"):
        sorted_checksum(iter(named))  # the model's order is not the name order
