"""The config's resources as a layout (who needs what, where), checked against the cluster before any model
loads, then realised as Ray placement groups."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from embrl.rollout.tp_layout import COLOCATED_SHARE, engine_bundles


class PlacementError(RuntimeError):
    pass


@dataclass
class RolePlan:
    role: str  # engine | actor | reference
    count: int
    per_member: Dict[str, float]  # resources one member asks for
    group: str  # which placement group it lives in
    nodes: int = 1  # actor/reference: members spread over this many nodes
    span: int = 1  # bundles one member owns: a tensor-parallel engine's workers, one GPU bundle each (tp_layout)
    first_bundle: int = 0  # in a shared group: the bundle the first member takes


@dataclass
class Layout:
    roles: List[RolePlan]
    groups: Dict[str, List[Dict[str, float]]] = field(default_factory=dict)  # placement group -> bundles
    strategy: str = "PACK"
    strategies: Dict[str, str] = field(default_factory=dict)  # a group's own strategy, else `strategy`

    def strategy_of(self, group: str) -> str:
        return self.strategies.get(group, self.strategy)

    def need(self, resource: str) -> float:
        return sum(sum(b.get(resource, 0.0) for b in bundles) for bundles in self.groups.values())

    def role(self, name: str) -> Optional[RolePlan]:
        return next((r for r in self.roles if r.role == name), None)


def plan_layout(cfg: Any) -> Layout:
    ro, ln, ref = cfg.rollout, cfg.learner, cfg.reference
    need_ref = cfg.rft.init_kl_coef > 0
    n_actor = ln.num_nodes * ln.num_gpus_per_node
    n_ref = 1 if need_ref else 0  # one actor (config checks refuse more reference GPUs)
    if not cfg.resources.use_gpu:
        c = cfg.resources.actor_num_cpus
        roles = [RolePlan("engine", ro.num_engines, {"CPU": c}, "cpu"), RolePlan("actor", n_actor, {"CPU": c}, "cpu")]
        if need_ref:
            roles.append(RolePlan("reference", 1, {"CPU": c}, "cpu"))
        if ln.num_nodes == 1:
            return Layout(roles, {"cpu": [r.per_member for r in roles for _ in range(r.count)]})
        # ranks over several nodes on CPU (the gloo stand-in of a GPU cluster): the learner ranks' group spreads
        # them over the nodes, one node each when there is one rank per node; the engines spread as far as they can
        for r, group in zip(roles, ("engines", "actor", "reference")):
            r.group = group
        roles[1].nodes = ln.num_nodes
        strict = ln.num_gpus_per_node == 1
        return Layout(roles, {r.group: [dict(r.per_member) for _ in range(r.count)] for r in roles},
                      strategies={"engines": "SPREAD", "actor": "STRICT_SPREAD" if strict else "SPREAD"})
    tp = int(ro.tensor_parallel_size)
    if cfg.resources.colocate_all:
        bundles = [{"GPU": 1.0, "CPU": 1.0} for _ in range(n_actor)]
        # TP > 1: the engine actor holds nothing; vLLM's workers take COLOCATED_SHARE of each of its tp bundles
        engine = {"GPU": COLOCATED_SHARE} if tp == 1 else {"GPU": 0.0, "CPU": 0.0}
        roles = [RolePlan("engine", ro.num_engines, engine, "shared", span=tp),
                 RolePlan("actor", n_actor, {"GPU": COLOCATED_SHARE}, "shared", ln.num_nodes)]
        if need_ref:  # the last GPU, away from rank 0 (which saves checkpoints and leads the weight broadcast)
            roles.append(RolePlan("reference", n_ref, {"GPU": COLOCATED_SHARE}, "shared", ref.num_nodes, first_bundle=n_actor - 1))
        return Layout(roles, {"shared": bundles})
    # one single-GPU bundle per engine worker (vLLM refuses a bundle of more than one GPU); with TP > 1 the actor
    # takes the first bundle's CPU and its workers the GPUs
    engine = {"GPU": 1.0, "CPU": 1.0} if tp == 1 else {"GPU": 0.0, "CPU": 1.0}
    roles = [RolePlan("engine", ro.num_engines, engine, "engines", span=tp),
             RolePlan("actor", n_actor, {"GPU": 1.0, "CPU": 1.0}, "actor", ln.num_nodes)]
    groups = {"engines": [{"GPU": 1.0, "CPU": 1.0} for _ in range(ro.num_engines * tp)],
              "actor": [dict(roles[1].per_member) for _ in range(n_actor)]}
    if need_ref:
        if cfg.resources.colocate_actor_ref:
            roles[1].per_member = {"GPU": 0.5, "CPU": 0.5}
            roles.append(RolePlan("reference", n_ref, {"GPU": 0.5, "CPU": 0.5}, "actor", ref.num_nodes))
        else:
            roles.append(RolePlan("reference", n_ref, {"GPU": 1.0, "CPU": 1.0}, "reference", ref.num_nodes))
            groups["reference"] = [{"GPU": 1.0, "CPU": 1.0} for _ in range(n_ref)]
    return Layout(roles, groups)


def plan_sft_layout(cfg: Any) -> Layout:
    """`embrl sft`'s: the learner's ranks only, placed as in RFT (a GPU each, spread over learner.num_nodes)."""
    ln, res = cfg.learner, cfg.resources
    per = {"GPU": 1.0, "CPU": 1.0} if res.use_gpu else {"CPU": res.actor_num_cpus}
    group = "actor" if res.use_gpu or ln.num_nodes > 1 else "cpu"  # one CPU node: packed, as plan_layout does
    strategies = {} if group == "cpu" else {"actor": "STRICT_SPREAD" if ln.num_gpus_per_node == 1 else "SPREAD"}
    n = ln.num_nodes * ln.num_gpus_per_node
    return Layout([RolePlan("actor", n, per, group, ln.num_nodes)], {group: [dict(per) for _ in range(n)]}, strategies=strategies)


def check_fits(layout: Layout, nodes: List[Dict[str, float]]) -> None:
    """Fails fast, naming what is missing: totals, then whether each role's per-node share fits a node."""
    have = {k: sum(n.get(k, 0.0) for n in nodes) for k in ("GPU", "CPU")}
    for res in ("GPU", "CPU"):
        need = layout.need(res)
        if need > have[res] + 1e-9:
            parts = ", ".join(f"{r.role} {r.count} x {r.per_member.get(res, 0):g}" for r in layout.roles if r.per_member.get(res))
            raise PlacementError(f"the layout needs {need:g} {res}s ({parts}; placement groups: "
                                 f"{ {g: len(b) for g, b in layout.groups.items()} }) but the cluster has {have[res]:g}")
    for g, bundles in layout.groups.items():
        if layout.strategy_of(g) == "STRICT_SPREAD" and len(bundles) > len(nodes):
            raise PlacementError(f"placement group '{g}' puts its {len(bundles)} members on {len(bundles)} different nodes "
                                 f"('learner.num_nodes') but the cluster has {len(nodes)} node(s)")
    max_gpu_node = max((n.get("GPU", 0.0) for n in nodes), default=0.0)
    eng = layout.role("engine")
    if eng is not None and eng.span > 1 and nodes and eng.span > max_gpu_node + 1e-9:
        raise PlacementError(f"an engine with 'rollout.tensor_parallel_size'={eng.span} needs {eng.span} GPUs on one node "
                             f"(largest node has {max_gpu_node:g})")
    for r in layout.roles:
        if r.role in ("actor", "reference") and r.per_member.get("GPU"):
            per_node = r.count // max(r.nodes, 1)
            if per_node * r.per_member["GPU"] > max_gpu_node + 1e-9 and r.group != "shared":
                raise PlacementError(f"{r.role}: {per_node} ranks per node x {r.per_member['GPU']:g} GPU do not fit a node "
                                     f"(largest node has {max_gpu_node:g} GPUs)")


def cluster_nodes() -> List[Dict[str, float]]:
    import ray

    return [n["Resources"] for n in ray.nodes() if n.get("Alive")]


def create_groups(layout: Layout, timeout_s: float):
    """One placement group per layout group; waits for each with a bound, naming the one that did not fit."""
    import ray
    from ray.util.placement_group import placement_group, remove_placement_group

    check_fits(layout, cluster_nodes())
    pgs = {}
    for name, bundles in layout.groups.items():
        pg = placement_group(bundles, strategy=layout.strategy_of(name))
        pgs[name] = pg
        ready, _ = ray.wait([pg.ready()], timeout=timeout_s)
        if not ready:
            for p in pgs.values():
                remove_placement_group(p)
            raise PlacementError(f"placement group '{name}' ({len(bundles)} bundles of {bundles[0]}) was not placed within "
                                 f"{timeout_s:g} s ('resources.placement_timeout_s'); the cluster has {cluster_nodes()}")
    return pgs


def actor_options(layout: Layout, pgs: Dict[str, Any], role: str) -> List[Dict[str, Any]]:
    """Ray `.options(...)` per member of a role: its bundle and its share of it."""
    from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

    plan = layout.role(role)
    if plan is None:
        return []
    opts = []
    offset = 0
    if plan.group == "cpu":  # CPU bundles are laid out role after role
        for r in layout.roles:
            if r.role == role:
                break
            offset += r.count
    for i in range(plan.count):
        if plan.span > 1:  # the first of the engine's own bundles; vLLM places its workers in all of them
            bundle = engine_bundles(plan.span, i)[0]
        else:
            bundle = offset + i if plan.group == "cpu" else (plan.first_bundle + i) % len(layout.groups[plan.group])
        opts.append({
            "num_cpus": plan.per_member.get("CPU", 0.0),
            "num_gpus": plan.per_member.get("GPU", 0.0),
            # a TP engine's workers are child tasks: vLLM finds the group through get_current_placement_group(),
            # which is None unless the children are captured
            "scheduling_strategy": PlacementGroupSchedulingStrategy(pgs[plan.group], placement_group_bundle_index=bundle,
                                                                    placement_group_capture_child_tasks=plan.span > 1),
        })
    return opts


def wait_ready(named_refs: Dict[str, Any], timeout_s: float) -> None:
    """Actor start-up with a bound: names the actor that did not come up (or died coming up)."""
    import ray

    deadline = time.time() + timeout_s
    pending = dict(named_refs)
    while pending:
        ready, _ = ray.wait(list(pending.values()), num_returns=1, timeout=max(0.0, deadline - time.time()))
        if not ready:
            raise PlacementError(f"actor(s) did not start within {timeout_s:g} s ('rollout.start_timeout_s'): {', '.join(sorted(pending))}")
        for name, ref in list(pending.items()):
            if ref == ready[0]:
                try:
                    ray.get(ref)
                except Exception as e:
                    raise PlacementError(f"actor {name} failed to start: {str(e).splitlines()[-1] if str(e) else type(e).__name__}") from e
                del pending[name]
