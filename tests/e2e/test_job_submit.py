"""The launch path a cluster user takes: a Ray head on 127.0.0.1, `embrl submit` of the dry-run configuration as
a Ray job, SUCCEEDED, a checkpoint on disk; then that head (and no other cluster) is stopped."""

import os
import socket
import subprocess
import sys
import tempfile

import pytest

from tests.conftest import ROOT
from tests.ray_head import stop_cluster

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_submit_dry_run_as_a_ray_job(tmp_path):
    bindir = os.path.dirname(os.path.abspath(sys.executable))  # a relative interpreter path would not resolve in the job
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", PATH=f"{bindir}:{os.environ.get('PATH', '')}", RAY_USAGE_STATS_ENABLED="0")
    port, dash = _free_port(), _free_port()
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    start = subprocess.run([os.path.join(bindir, "ray"), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                            "--dashboard-host", "127.0.0.1", "--dashboard-port", str(dash), "--num-cpus", "4", "--disable-usage-stats",
                            "--temp-dir", temp], env=env, capture_output=True, text=True, timeout=180)
    assert start.returncode == 0, start.stderr[-2000:]
    try:
        out = tmp_path / "run"
        p = subprocess.run([sys.executable, "-m", "launch.cli", "submit", "--address", f"http://127.0.0.1:{dash}", "--timeout", "900",
                            "--config", "configs/dry_run.yaml", f"model.path={tmp_path}/model", f"data.dataset_dir={tmp_path}/data",
                            f"logging.output_dir={out}", "rft.max_steps=1", "checkpoint.save_steps=1", "resources.ray_address=auto",
                            "logging.progress_bar=false"],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
        assert p.returncode == 0, (p.stdout[-3000:], p.stderr[-3000:])
        assert "SUCCEEDED" in p.stdout
        ck = out / "checkpoints" / "step_000001"
        assert (ck / "COMPLETE").exists() and (ck / "model" / "config.json").exists()
    finally:
        assert stop_cluster(temp, port) > 0  # this head only: `ray stop --force` would also stop the session's cluster
