"""Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER at import: the CLI sets it first, for local clusters only."""

import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT

PROBE = """
import sys
from embrl.config import load_config
from actors.cluster import bind_local_to_loopback
bind_local_to_loopback(load_config(None, sys.argv[1:]))
from ray._private import ray_constants
print(ray_constants.ENABLE_RAY_CLUSTER)
"""


def _probe(env_extra, *overrides):
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "RAY_ADDRESS")}
    env.update(env_extra)
    p = subprocess.run([sys.executable, "-c", PROBE, *overrides], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout.strip()


@pytest.mark.parametrize("env", [{}, {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "1"}])
def test_local_cluster_is_loopback_only(env):
    assert _probe(env) == "False"  # Ray's "multi-node" switch off: every port binds to 127.0.0.1


@pytest.mark.parametrize("env, overrides", [({}, ["resources.ray_address=10.0.0.1:6379"]), ({"RAY_ADDRESS": "http://10.0.0.1:8265"}, [])])
def test_joining_a_cluster_leaves_ray_as_it_is(env, overrides):
    assert _probe(env, *overrides) == "True"


def test_init_ray_refuses_a_local_cluster_after_ray_was_imported_without_it():
    code = ("import ray\nfrom embrl.config import load_config\nfrom actors.cluster import init_ray\n"
            "try:\n    init_ray(load_config(None, ['resources.use_gpu=false', 'resources.num_cpus=1']))\n"
            "except RuntimeError as e:\n    print('refused:', e)\n")
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "RAY_ADDRESS")}
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.startswith("refused: a local Ray cluster would listen on every interface"), p.stderr[-2000:]
