"""The memory model (issue 45 item 4): its parts against what a learner holds on CPU for a tiny model (tensor bytes,
exactly; activations saved for backward, within 25%), the paper presets' estimates at 7B, and the refusal."""

import os
import subprocess
import sys

import pytest
import torch

from embrl.config import ConfigError, load_config
from embrl.memory_model import GIB, activation_parts, estimate, learner_rank, model_shape
from launch.cli import check_memory
from tests.cli_run import run
from tests.conftest import CONFIGS, ROOT


@pytest.fixture(scope="module")
def text_model(tmp_path_factory):
    d = tmp_path_factory.mktemp("mm") / "text"
    subprocess.run([sys.executable, "-m", "launch.cli", "model", "tiny", "--kind", "qwen2", "--out", str(d)], cwd=ROOT, check=True,
                   capture_output=True)
    return str(d)


def _learner(path, *over):
    from embrl.learner.policy import PolicyLearner

    cfg = load_config(None, [f"model.path={path}", "model.kind=qwen2", "learner.backend=torch", "learner.num_gpus_per_node=1",
                             "model.dtype=float32", "resources.use_gpu=false", "learner.share_prefix=false", *over])
    return cfg, PolicyLearner(path, cfg, device="cpu")


def _bytes(tensors):
    return sum(t.numel() * t.element_size() for t in tensors)


def test_weights_gradients_and_optimizer_are_the_tensors_a_learner_holds(text_model):
    cfg, L = _learner(text_model)
    m = model_shape(text_model)
    est = learner_rank(cfg, m, 1, 64, 63, 1, 0, 4, False)
    params = list(L.model.parameters())
    assert est["weights"] == _bytes(params) == m.params * 4
    ids = torch.randint(20, m.vocab - 1, (1, 64))
    logits = L._forward({"input_ids": ids}, 0)
    torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), ids[:, 1:].reshape(-1)).backward()
    assert est["gradients"] == _bytes(p.grad for p in params)
    L.optimizer.step()
    state = [t for st in L.optimizer.state.values() for k, t in st.items() if k != "step"]
    assert est["optimizer"] == _bytes(state)  # fp32 weights: Adam's two moments, no master copy


@pytest.mark.parametrize("checkpointing", [False, True])
def test_activation_estimate_against_what_backward_keeps(text_model, checkpointing):
    """Saved-tensor hooks count every storage autograd keeps for backward (parameters excluded)."""
    cfg, L = _learner(text_model, f"model.gradient_checkpointing={str(checkpointing).lower()}")
    m = model_shape(text_model)
    T = 1024
    ids = torch.randint(20, m.vocab - 1, (1, T))
    seen = {(p.untyped_storage().data_ptr(), p.untyped_storage().nbytes()) for p in L.model.parameters()}
    kept = [0]

    def pack(t):
        key = (t.untyped_storage().data_ptr(), t.untyped_storage().nbytes())
        if key not in seen:
            seen.add(key)
            kept[0] += t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        logits = L._forward({"input_ids": ids}, 0)
        loss = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), ids[:, 1:].reshape(-1))
    loss.backward()
    parts = activation_parts(m, 4, checkpointing, T, T - 1)
    ratio = kept[0] / (parts["layers"] + parts["logits"])  # what forward saves (the rebuilt layer and the gradient come later)
    assert parts["rebuilt_layer"] > 0 if checkpointing else parts["rebuilt_layer"] == 0
    assert 0.75 < ratio < 1.33, ratio


def test_paper_presets_fit_80_gib_and_a_smaller_gpu_is_refused_with_the_numbers():
    for preset, sft in (("rft_paper.yaml", False), ("rft_paper_release.yaml", False), ("sft_paper.yaml", True)):
        cfg = load_config(os.path.join(CONFIGS, preset))
        est = estimate(cfg, sft)
        assert est["params"] == 8_292_166_656 and all(v < 80 * GIB for v in est["peak"].values()), (preset, est["peak"])
        check_memory(cfg, sft)
    with pytest.raises(ConfigError, match=r"learner rank: 28\.0 GiB > 24 GiB"):
        check_memory(load_config(os.path.join(CONFIGS, "rft_paper.yaml"), ["resources.gpu_memory_gib=24"]))
    # without checkpointing the activations at RFT's 7,096 tokens grow about 5x
    off = estimate(load_config(os.path.join(CONFIGS, "rft_paper.yaml"), ["model.gradient_checkpointing=false"]))
    assert off["roles"]["learner rank"]["activations"] > 4 * estimate(load_config(os.path.join(CONFIGS, "rft_paper.yaml")))["roles"]["learner rank"]["activations"]


def test_config_memory_prints_the_table():
    rc, out, err = run("config", "memory", "--config", os.path.join(CONFIGS, "rft_paper_release.yaml"))
    assert rc == 0, err
    assert "| learner rank | 4.0 | 5.3 | 0.0 |" in out and "colocated GPU (weight sync)" in out


@pytest.mark.parametrize("bucket_mib", [0.5, 1.2, 64])
def test_the_ipc_buffer_estimate_is_the_largest_bucket_a_sync_of_the_tiny_model_holds(text_model, bucket_mib):
    """The IPC path's sync buffer: one bucket (issue 45 item 4), against the buckets the learner plans from its own
    parameters (embedding 1 MiB, two layers of 0.56 MiB, float32)."""
    from embrl.learner.weight_sync import bucket_layout, param_meta, plan_buckets

    cfg, L = _learner(text_model, "rollout.sync_backend=ipc", "resources.colocate_all=true", "rollout.num_engines=1",
                      f"rollout.ipc_bucket_mib={bucket_mib}")
    meta = param_meta([(n, p) for n, p in L.model.named_parameters() if p.requires_grad])
    held = max(bucket_layout([meta[i] for i in b])[1] for b in plan_buckets(meta, int(bucket_mib * 2 ** 20)))
    est = learner_rank(cfg, model_shape(text_model), 1, 64, 63, 1, 0, 4, False)["sync_buffers"]
    assert 0.999 * held <= est < 1.1 * held, (held, est)  # held: each tensor 64-byte aligned
