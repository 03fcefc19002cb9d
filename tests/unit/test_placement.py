"""Layouts from the config's resources, checked against a cluster's nodes before any model loads."""

import os

import pytest

from actors.placement import PlacementError, check_fits, plan_layout
from embrl.config import load_config
from tests.conftest import CONFIGS

NODE = {"GPU": 8.0, "CPU": 32.0}


def test_paper_layout_with_a_reference_reserves_one_gpu_for_it():
    """The reference is one actor (issue 45 item 4: it reserved 8 GPUs and used one)."""
    cfg = load_config(os.path.join(CONFIGS, "rft_paper.yaml"), ["rft.init_kl_coef=0.01"])
    lay = plan_layout(cfg)
    assert lay.need("GPU") == 17 and {g: len(b) for g, b in lay.groups.items()} == {"engines": 8, "actor": 8, "reference": 1}
    check_fits(lay, [NODE] * 3)
    with pytest.raises(PlacementError, match=r"needs 17 GPUs \(engine 8 x 1, actor 8 x 1, reference 1 x 1.*cluster has 8"):
        check_fits(lay, [NODE])
    from embrl.config import ConfigError

    with pytest.raises(ConfigError, match=r"reference.num_gpus_per_node.*got 1 x 8"):
        load_config(os.path.join(CONFIGS, "rft_paper.yaml"), ["rft.init_kl_coef=0.01", "reference.num_gpus_per_node=8"])


def test_colocated_reference_takes_the_last_gpu():
    from actors.placement import actor_options

    lay = plan_layout(load_config(os.path.join(CONFIGS, "rft_paper_release.yaml"), ["rft.init_kl_coef=0.01"]))
    ref = lay.role("reference")
    assert ref.count == 1 and ref.first_bundle == 7
    opts = actor_options(lay, {"shared": None}, "reference")
    assert opts[0]["scheduling_strategy"].placement_group_bundle_index == 7


def test_paper_layout_without_kl_builds_no_reference():
    lay = plan_layout(load_config(os.path.join(CONFIGS, "rft_paper.yaml")))
    assert lay.role("reference") is None and lay.need("GPU") == 16


def test_release_layout_is_colocated_on_one_node():
    lay = plan_layout(load_config(os.path.join(CONFIGS, "rft_paper_release.yaml")))
    assert list(lay.groups) == ["shared"] and lay.need("GPU") == 8
    assert lay.role("engine").per_member["GPU"] + lay.role("actor").per_member["GPU"] <= 1.0
    check_fits(lay, [NODE])


def test_ranks_per_node_must_fit_a_node():
    cfg = load_config(os.path.join(CONFIGS, "rft_paper.yaml"), ["learner.num_gpus_per_node=16", "rollout.num_engines=2"])
    with pytest.raises(PlacementError, match="actor: 16 ranks per node"):
        check_fits(plan_layout(cfg), [NODE] * 4)


def test_cpu_layout_counts_cpus():
    cfg = load_config(os.path.join(CONFIGS, "test_cpu.yaml"), ["rollout.num_engines=6", "resources.actor_num_cpus=1"])
    with pytest.raises(PlacementError, match="CPUs"):
        check_fits(plan_layout(cfg), [{"CPU": 4.0}])


def test_cpu_layout_over_two_learner_nodes_puts_one_rank_on_each():
    cfg = load_config(os.path.join(CONFIGS, "test_cpu.yaml"), ["learner.num_nodes=2", "resources.actor_num_cpus=1"])
    lay = plan_layout(cfg)
    assert lay.groups == {"engines": [{"CPU": 1.0}] * 2, "actor": [{"CPU": 1.0}] * 2}
    assert lay.strategy_of("actor") == "STRICT_SPREAD" and lay.strategy_of("engines") == "SPREAD"
    check_fits(lay, [{"CPU": 2.0}] * 2)
    with pytest.raises(PlacementError, match=r"'actor' puts its 2 members on 2 different nodes .*cluster has 1 node"):
        check_fits(lay, [{"CPU": 8.0}])
    single = plan_layout(load_config(os.path.join(CONFIGS, "test_cpu.yaml")))
    assert list(single.groups) == ["cpu"] and single.strategy_of("cpu") == "PACK"


def _tp2(config, *extra):
    return plan_layout(load_config(os.path.join(CONFIGS, config), ["rollout.tensor_parallel_size=2", "rollout.num_engines=4", *extra]))


def test_tp2_engines_own_two_single_gpu_bundles_and_capture_their_workers():
    """vLLM's Ray executor refuses a bundle of more than one GPU and finds its placement group only when the engine
    actor captures child tasks; before, an engine asked for 2 GPUs itself and its workers could not be placed."""
    from actors.placement import actor_options

    lay = _tp2("rft_paper.yaml")
    assert lay.groups["engines"] == [{"GPU": 1.0, "CPU": 1.0}] * 8 and lay.need("GPU") == 16
    assert lay.role("engine").per_member == {"GPU": 0.0, "CPU": 1.0} and lay.role("engine").span == 2
    opts = actor_options(lay, {"engines": "pg-engines", "actor": "pg-actor"}, "engine")
    assert [o["scheduling_strategy"].placement_group_bundle_index for o in opts] == [0, 2, 4, 6]
    assert all(o["num_gpus"] == 0 and o["scheduling_strategy"].placement_group_capture_child_tasks for o in opts)
    assert all(o["scheduling_strategy"].placement_group == "pg-engines" for o in opts)
    learner = actor_options(lay, {"engines": "pg-engines", "actor": "pg-actor"}, "actor")
    assert not any(o["scheduling_strategy"].placement_group_capture_child_tasks for o in learner)
    check_fits(lay, [NODE] * 2)
    with pytest.raises(PlacementError, match="'rollout.tensor_parallel_size'=2 needs 2 GPUs on one node"):
        check_fits(lay, [{"GPU": 1.0, "CPU": 8.0}] * 16)


def test_tp2_colocated_engines_share_the_learners_bundles():
    from actors.placement import actor_options
    from embrl.rollout.tp_layout import COLOCATED_SHARE, tp_launch

    lay = _tp2("rft_paper_release.yaml", "rollout.sync_backend=object_store")
    assert list(lay.groups) == ["shared"] and len(lay.groups["shared"]) == 8 and lay.need("GPU") == 8
    opts = actor_options(lay, {"shared": "pg"}, "engine")
    assert [o["scheduling_strategy"].placement_group_bundle_index for o in opts] == [0, 2, 4, 6]
    assert all(o["num_gpus"] == 0 and o["scheduling_strategy"].placement_group_capture_child_tasks for o in opts)
    # on every GPU: a learner rank and one engine worker, each COLOCATED_SHARE (the worker's share via vLLM's env)
    assert float(tp_launch(2, 1, True)["env"]["VLLM_RAY_PER_WORKER_GPUS"]) == COLOCATED_SHARE
    assert lay.role("actor").per_member["GPU"] + COLOCATED_SHARE <= 1.0
    check_fits(lay, [NODE])


def test_tp1_engines_keep_one_bundle_each():
    from actors.placement import actor_options

    lay = plan_layout(load_config(os.path.join(CONFIGS, "rft_paper.yaml")))
    opts = actor_options(lay, {"engines": "pg", "actor": "pa"}, "engine")
    assert [o["scheduling_strategy"].placement_group_bundle_index for o in opts] == list(range(8))
    assert all(o["num_gpus"] == 1.0 and not o["scheduling_strategy"].placement_group_capture_child_tasks for o in opts)
