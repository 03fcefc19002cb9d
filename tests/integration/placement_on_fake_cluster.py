"""Run as a script (its own Ray cluster): 3 simulated nodes with 8 fake GPUs each."""

import json
import os
import sys
import time

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"

import ray  # noqa: E402
from ray.cluster_utils import Cluster  # noqa: E402

from actors.placement import PlacementError, actor_options, create_groups, plan_layout  # noqa: E402
from embrl.config import load_config  # noqa: E402


@ray.remote(num_cpus=0)
class Probe:
    def where(self):
        return ray.get_runtime_context().get_node_id(), [str(g) for g in ray.get_gpu_ids()]


def main(configs_dir):
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 16, "num_gpus": 8, "node_ip_address": "127.0.0.1"})
    for _ in range(2):
        cluster.add_node(num_cpus=16, num_gpus=8, node_ip_address="127.0.0.1")
    ray.init(address=cluster.address)
    out = {}
    try:
        cfg = load_config(os.path.join(configs_dir, "rft_paper.yaml"), ["rft.init_kl_coef=0.01", "resources.placement_timeout_s=20"])
        lay = plan_layout(cfg)
        pgs = create_groups(lay, 20)
        for role in ("engine", "actor", "reference"):
            probes = [Probe.options(**o).remote() for o in actor_options(lay, pgs, role)]
            where = ray.get([p.where.remote() for p in probes])
            out[role] = {"nodes": sorted({w[0] for w in where}), "gpus": [w[1] for w in where]}
        for pg in pgs.values():
            ray.util.remove_placement_group(pg)
        rel = load_config(os.path.join(configs_dir, "rft_paper_release.yaml"))
        lay = plan_layout(rel)
        pgs = create_groups(lay, 20)
        where = ray.get([Probe.options(**o).remote().where.remote() for o in actor_options(lay, pgs, "engine") + actor_options(lay, pgs, "actor")])
        out["colocated"] = {"nodes": sorted({w[0] for w in where}), "pairs": [(where[i][1], where[8 + i][1]) for i in range(8)]}
        for pg in pgs.values():
            ray.util.remove_placement_group(pg)
        big = load_config(os.path.join(configs_dir, "rft_paper.yaml"), ["rft.init_kl_coef=0.01", "rollout.num_engines=16"])
        t = time.time()
        try:
            create_groups(plan_layout(big), 20)
            out["impossible"] = "placed"
        except PlacementError as e:
            out["impossible"] = str(e)
        out["impossible_seconds"] = time.time() - t
    finally:
        ray.shutdown()
        cluster.shutdown()
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1])
