"""`embrl submit`: `ray job submit` for cluster training, with a working directory that stays far below Ray's
100 MB upload limit (no .venv, runs, checkpoints or data caches) and the runtime environment the actors need."""

from __future__ import annotations

import os
import shlex
import time
from typing import Dict, List, Optional

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXCLUDES = [".venv", ".git", "runs", "**/checkpoints", "**/__pycache__", ".pytest_cache", ".hypothesis", ".ruff_cache",
            "*.safetensors", "*.pt", "*.egg-info"]
TERMINAL = {"SUCCEEDED", "FAILED", "STOPPED"}
AGENT_WAIT_S = 60  # how long a submission waits for a just-started head's job agent


def runtime_env(extra_env: Optional[Dict[str, str]] = None, use_gpu: bool = True) -> Dict:
    env = {"OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    if not use_gpu:
        env.update(DS_ACCELERATOR="cpu", VLLM_ENABLE_V1_MULTIPROCESSING="0", VLLM_CPU_KVCACHE_SPACE="1")
    env.update(extra_env or {})
    return {"working_dir": ROOT, "excludes": EXCLUDES, "env_vars": env}


def entrypoint(config: str, overrides: List[str], command: str = "train") -> str:
    return " ".join(["python", "-m", "launch.cli", command, "--config", shlex.quote(config), *map(shlex.quote, overrides)])


def submit(address: str, config: str, overrides: List[str], wait: bool = True, timeout_s: float = 3600, use_gpu: bool = True,
           job_id: Optional[str] = None) -> Dict[str, str]:
    from ray.job_submission import JobSubmissionClient

    client = JobSubmissionClient(address)
    deadline = time.time() + AGENT_WAIT_S
    while True:
        try:
            jid = client.submit_job(entrypoint=entrypoint(config, overrides), runtime_env=runtime_env(use_gpu=use_gpu), submission_id=job_id)
            break
        except RuntimeError as e:
            # right after `ray start` the head's job agent may not have registered yet (Ray says: try again later)
            if "No available agent" not in str(e) or time.time() > deadline:
                raise
            time.sleep(2)
    print(f"submitted job {jid} to {address}: {entrypoint(config, overrides)}")
    if not wait:
        return {"job_id": jid, "status": "PENDING"}
    deadline = time.time() + timeout_s
    status = "PENDING"
    while time.time() < deadline:
        status = str(client.get_job_status(jid)).split(".")[-1]
        if status in TERMINAL:
            break
        time.sleep(2)
    logs = client.get_job_logs(jid)
    print(logs[-4000:])
    return {"job_id": jid, "status": status, "logs": logs}
