import os

import pytest

from embrl.config import load_config
from tests.conftest import CONFIGS, ROOT


@pytest.fixture(scope="session")
def ray_cluster():
    """One local Ray cluster on 127.0.0.1 for the integration tests; stopped at the end."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    import ray

    # vLLM engines in these actors run their engine core in a child process, vLLM's default and production's: every
    # weight-sync payload then crosses vLLM's msgpack encoder (in-process, a payload it refuses went through)
    ray.init(num_cpus=4, include_dashboard=False, _node_ip_address="127.0.0.1", configure_logging=False, log_to_driver=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "DS_ACCELERATOR": "cpu", "TOKENIZERS_PARALLELISM": "false", "CUDA_VISIBLE_DEVICES": "",
                                          "VLLM_ENABLE_V1_MULTIPROCESSING": "1", "VLLM_CPU_KVCACHE_SPACE": "1", "VLLM_HOST_IP": "127.0.0.1"}})
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def shared_models(tmp_path_factory):
    """Tiny models and datasets built once per session."""
    root = tmp_path_factory.mktemp("shared")
    return str(root)


def mock_cfg(tmp, shared, *overrides):
    return load_config(os.path.join(CONFIGS, "test_cpu.yaml"), [
        f"model.path={shared}/tiny-text", f"data.dataset_dir={shared}/rft-text", f"logging.output_dir={tmp}/run",
        f"data.src={ROOT}/data/alfred/alfred_subset_train.jsonl", *overrides])
