"""Learner settings that only matter on GPU nodes (issue 45 item 5), checked on the shipped presets."""

import pytest

from actors.cluster import actor_env, actor_threads
from embrl.config import load_config
from embrl.learner.policy import deepspeed_config
from launch.submit import runtime_env

PAPER = ["configs/rft_paper.yaml", "configs/rft_paper_release.yaml", "configs/rft_online_paper.yaml"]


@pytest.mark.parametrize("preset", PAPER)
def test_bf16_gradients_accumulate_in_fp32(preset):
    """Summed in bf16 over the paper's 16 micro-batches a step, gradients keep 8 mantissa bits per addition: the
    DeepSpeed config asks for fp32 accumulation (ZeRO-3 reads it as its gradient_accumulation_dtype)."""
    from deepspeed.runtime.config import DeepSpeedConfig

    cfg = load_config(preset, [])
    ranks = cfg.learner.num_nodes * cfg.learner.num_gpus_per_node
    ds = deepspeed_config(cfg, ranks, cuda=True)
    assert ds["bf16"]["enabled"] and ds["data_types"] == {"grad_accum_dtype": "fp32"}
    assert ds["gradient_accumulation_steps"] * ds["train_micro_batch_size_per_gpu"] * ranks == cfg.rft.train_batch_size
    assert DeepSpeedConfig(ds).grad_accum_dtype == "fp32"  # DeepSpeed's own reading of it
    cpu = deepspeed_config(cfg, ranks, cuda=False)  # no bf16 on CPU: nothing to widen
    assert not cpu["bf16"]["enabled"] and "data_types" not in cpu


def test_learner_threads_follow_the_node_on_gpu_runs():
    """OMP_NUM_THREADS=1 on a GPU node left DeepSpeed's CPU Adam (learner.adam_offload) one thread: a rank takes its
    node's CPUs over its GPUs; CPU runs keep 1; resources.actor_threads still wins."""
    gpu = load_config("configs/rft_paper.yaml", [])
    assert gpu.resources.actor_threads is None
    assert actor_threads(gpu, 96, 8) == 12 and actor_threads(gpu, 4, 8) == 1 and actor_threads(gpu, None, 0) == 1
    assert "OMP_NUM_THREADS" not in actor_env(gpu)
    assert "OMP_NUM_THREADS" not in runtime_env(use_gpu=True)["env_vars"]
    cpu = load_config("configs/test_cpu.yaml", [])
    assert actor_threads(cpu, 96, 0) == 1 and actor_env(cpu)["OMP_NUM_THREADS"] == "1"
    assert runtime_env(use_gpu=False)["env_vars"]["OMP_NUM_THREADS"] == "1"
    two = load_config("configs/rft_paper.yaml", ["resources.actor_threads=2"])
    assert actor_threads(two, 96, 8) == 2 and actor_env(two)["OMP_NUM_THREADS"] == "2"


@pytest.mark.parametrize("preset", PAPER + ["configs/sft_paper.yaml"])
def test_paper_presets_checkpoint_activations(preset):
    """~6 MB of activations per token over Qwen2.5-VL-7B's 28 layers: ~43 GB at RFT's 7,096-token maximum."""
    cfg = load_config(preset, [])
    assert cfg.model.gradient_checkpointing and cfg.model.dtype == "bfloat16"
