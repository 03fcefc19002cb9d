import json
import os
import subprocess
import sys

import pytest

from tests.conftest import CONFIGS, ROOT

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def test_paper_and_release_layouts_on_a_simulated_3_node_cluster():
    p = subprocess.run([sys.executable, os.path.join(ROOT, "tests", "integration", "placement_on_fake_cluster.py"), CONFIGS],
                       cwd=ROOT, capture_output=True, text=True, timeout=600, env=dict(os.environ, PYTHONPATH=ROOT))
    line = next((x for x in p.stdout.splitlines() if x.startswith("RESULT ")), None)
    assert line, p.stderr[-3000:]
    r = json.loads(line[len("RESULT "):])
    for role in ("engine", "actor"):
        assert len(r[role]["nodes"]) == 1, role  # each group packed on one 8-GPU node
        assert sorted(g for gs in r[role]["gpus"] for g in gs) == [str(i) for i in range(8)], role  # one GPU each
    assert len(r["reference"]["nodes"]) == 1 and [len(g) for g in r["reference"]["gpus"]] == [1]  # one actor, one GPU
    assert len({r[k]["nodes"][0] for k in ("engine", "actor", "reference")}) == 3  # the three groups on three nodes
    assert len(r["colocated"]["nodes"]) == 1 and all(e == a for e, a in r["colocated"]["pairs"])  # engine i shares actor i's GPU
    assert "needs 25 GPUs" in r["impossible"] and "cluster has 24" in r["impossible"] and r["impossible_seconds"] < 5
