"""experimental.stream (no round barrier) through the real loop, and experimental.partial_group through the driver's own
generation code on engines that cost no CPU (bench/sleep_engines.py: lanes of one async actor running the mock
policy) without a learner: a "step" takes a round from the buffer and moves the engines to the next version."""

import json

import pytest
import ray

from bench.sleep_engines import lean_actors, lean_driver, lean_train, shutdown_lean
from embrl.round_result import add_counts
from tests.integration.conftest import mock_cfg

pytestmark = pytest.mark.ray


@pytest.fixture(scope="module")
def lean(ray_cluster, shared_models, tmp_path_factory):
    """The buffer and the engine pool for the module's runs (reset by each lean driver); the reward worker, which
    holds the run's filter settings, is made per run."""
    from actors.reward_buffer import RewardWorker

    cfg = mock_cfg(tmp_path_factory.mktemp("lean"), shared_models)
    buffer, reward, pool = lean_actors(cfg, "policy")
    ray.kill(reward)
    made = []

    def make(tmp_path, engines, *over):
        cfg = mock_cfg(tmp_path, shared_models, "rft.num_episodes=20", *over)
        reward = RewardWorker.options(num_cpus=0).remote(cfg, buffer)
        made.append(reward)
        return lean_driver(cfg, engines, (buffer, reward, pool))

    yield make
    shutdown_lean([buffer, pool, *made])


def _run(d, steps):
    hist = lean_train(d, steps)
    add_counts(d.counters, d.drain_stream())
    c = d.counters
    left = ray.get(d.buffer.num_samples.remote())
    assert c["samples_generated"] == c["samples_scored"]  # every sample scored once
    # ... and then filtered out, trained, dropped as stale or still in the buffer: none lost, none twice
    assert c["samples_scored"] - c["samples_kept"] + c["samples_trained"] + c["samples_stale_dropped"] + left == c["samples_scored"]
    keys = [tuple(g["key"]) for g in d.trained_groups]
    assert len(keys) == len(set(keys)) and c["samples_trained"] == sum(g["samples"] for g in d.trained_groups)
    return hist


def test_partial_groups_train_exactly_what_whole_groups_do(lean, tmp_path):
    # bounds where 2 of 4 samples can decide a group: the feasible rule stops those early and trains the same groups
    common = ("rollout.mock.accuracy=0.6", "filter.lower=0.75", "filter.upper=1.0", "rft.max_generation_rounds=12")
    runs = {}
    for name, over in (("whole", ()), ("partial", ("experimental.partial_group=2",))):
        d = lean(tmp_path / name, 2, *common, *over)
        _run(d, 3)
        runs[name] = ([(g["key"], g["version"], g["metric"]) for g in d.trained_groups], dict(d.counters))
        # experimental.stream off: the barrier fill, nothing left running and every round on policy
        assert d.stream is None and not d.pool.inflight and all(g["version"] == g["step"] - 1 for g in d.trained_groups)
    assert runs["partial"][0] == runs["whole"][0]
    whole, part = runs["whole"][1], runs["partial"][1]
    assert part["groups_early_dropped"] > 0 and part["samples_generated"] < whole["samples_generated"]
    assert part["groups_scored"] == whole["groups_scored"]  # each group decided once, early or not


def test_history_rule_stops_groups_the_exact_rule_cannot_and_records_every_decided_sample(lean, tmp_path):
    # the curriculum's bounds on 4 samples: no 2 samples decide a group, so only the prompt's history can stop one
    common = ("rollout.mock.accuracy=0.5", "rollout.mock.per_prompt_spread=0.6", "filter.lower=0.25", "filter.upper=0.75",
              "data.max_samples=16", "rft.max_generation_rounds=12", "experimental.partial_group=2")
    # the auto threshold: the driver's per-round cost estimate, which the checkpoint must carry too
    rule = ("experimental.partial_rule=history", "experimental.history_decay=1.0", "experimental.partial_min_pass=null")
    d = lean(tmp_path / "history", 2, *common, *rule)
    _run(d, 2)
    state = json.loads(json.dumps(d.driver_state()))  # what a checkpoint writes, history included
    _run(d, 2)
    c = d.counters
    assert c["groups_early_dropped"] > 0 and c["samples_generated"] < 4 * c["groups_scored"]
    assert all(g["samples"] == 4 and 0.25 <= g["metric"] <= 0.75 for g in d.trained_groups)  # finished groups, exact decision
    # decay 1.0: the history holds every decided sample of every prompt once (early-dropped groups' 2 included)
    weights = {u: sum(d.prompt_history.get(u).values()) for u in d.prompt_history.for_uids([r["id"] for r in d.feeder.rows])}
    assert sum(weights.values()) == c["samples_scored"] and len(weights) == len(d.feeder.rows)
    # ... and what the auto threshold reads: every decided sample, every kept group
    assert (d.prompt_history.samples, d.prompt_history.kept) == (c["samples_scored"], c["groups_kept"])
    # a driver restored from the checkpoint state goes on exactly as the uninterrupted one: same decisions, same groups
    resumed = lean(tmp_path / "resumed", 2, *common, *rule)
    resumed.load_driver_state(state)
    ray.get(resumed.lanes.set_version.remote(resumed.version))
    lean_train(resumed, 2)  # (its counters hold the first two steps, its trained_groups the last two only)
    assert resumed.prompt_history.state_dict() == d.prompt_history.state_dict() and dict(resumed.counters) == dict(c)
    assert [(g["key"], g["metric"]) for g in resumed.trained_groups] == [(g["key"], g["metric"]) for g in d.trained_groups[-len(resumed.trained_groups):]]
    exact = lean(tmp_path / "feasible", 2, *common)
    _run(exact, 4)
    assert exact.counters["groups_early_dropped"] == 0 and exact.prompt_history is None


def test_stream_through_the_real_loop(ray_cluster, shared_models, tmp_path):
    # mock engine actors, the torch learner and the weight sync: the sync waits for the engines' last calls, whose
    # groups (tagged with the version that made them) train one step later; the end of the run drains and counts them
    from tests.integration.test_async_rollout import _accounting
    from tests.integration.test_rft_loop import _run as run_loop

    # stragglers (5x on 30% of calls) and small rounds: the lookahead trains, and what arrives too late is dropped
    s = run_loop(mock_cfg(tmp_path, shared_models, "experimental.stream=true", "rft.max_steps=3", "rollout.mock.latency_base_s=0.03",
                          "rollout.mock.straggler_prob=0.3", "rft.rollout_batch_size=4", "checkpoint.save_final=false"), keep_buffer=True)
    assert s["steps"] == 3 and set(s["engine_versions"]) == {3}
    _accounting(s)  # generated = scored = filtered + trained + stale-dropped + left in the buffer; no group twice
    lags = [(g["step"] - 1) - g["version"] for g in s["trained_groups"]]
    assert max(lags) <= 1 and 1 in lags  # within rft.max_staleness=1, and the lookahead did train
    assert s["counters"]["samples_trained"] == 3 * 16
