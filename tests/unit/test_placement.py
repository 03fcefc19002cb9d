"""Layouts from the config's resources, checked against a cluster's nodes before any model loads."""

import os

import pytest

from actors.placement import PlacementError, check_fits, plan_layout
from embrl.config import load_config
from tests.conftest import CONFIGS

NODE = {"GPU": 8.0, "CPU": 32.0}


def test_paper_layout_needs_three_8_gpu_nodes_with_a_reference():
    cfg = load_config(os.path.join(CONFIGS, "rft_paper.yaml"), ["rft.init_kl_coef=0.01"])
    lay = plan_layout(cfg)
    assert lay.need("GPU") == 24 and {g: len(b) for g, b in lay.groups.items()} == {"engines": 8, "actor": 8, "reference": 8}
    check_fits(lay, [NODE] * 3)
    with pytest.raises(PlacementError, match=r"needs 24 GPUs \(engine 8 x 1, actor 8 x 1, reference 8 x 1.*cluster has 8"):
        check_fits(lay, [NODE])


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
