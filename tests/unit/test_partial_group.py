"""filter.partial_group: the rule that decides after a group's first k samples whether to draw the rest, and the
scorer that puts the two parts together (the decision for a finished group must be the undivided group's)."""

import itertools
import random

import pytest

from embrl.config import ConfigError, load_config
from embrl.filter import can_still_pass, filter_group
from embrl.reward_filter import GroupScorer
from embrl.rollout.mock import MockBackend
from embrl.rollout.types import PromptRequest, SamplingParams


@pytest.mark.parametrize("n", [4, 8])
@pytest.mark.parametrize("bounds", [(0.1, 0.9), (0.25, 0.75), (0.5, 1.0), (0.75, 1.0), (0.0, 0.3)])
def test_feasible_rule_is_exact_for_full_match_fraction(n, bounds):
    # every sequence of full matches / misses: the rule says "can pass" exactly when some completion passes
    lo, hi = bounds
    for k in range(1, n):
        for head in itertools.product((0.0, 1.0), repeat=k):
            passes = any(filter_group(list(head) + list(rest), "full_match_fraction", lo, hi).kept
                         for rest in itertools.product((0.0, 1.0), repeat=n - k))
            assert can_still_pass(list(head), n, "full_match_fraction", lo, hi) == passes, (head, n, bounds)


def test_paper_bounds_can_never_stop_a_group_early():
    # the paper's filter drops only groups without a spread (0 or all n full matches): no k < n samples can decide that
    for k in range(1, 8):
        assert can_still_pass([0.0] * k, 8) and can_still_pass([1.0] * k, 8)


def test_feasible_rule_for_mean_accuracy_and_the_prefix_rule():
    rng = random.Random(0)
    for _ in range(300):
        n, k = 8, rng.randint(1, 7)
        lo, hi = sorted((rng.random(), rng.random()))
        head = [rng.choice([0.0, 1.0, rng.random()]) for _ in range(k)]
        # the mean is monotone in the rest: the extremes (all 0, all 1) bound every completion
        low_mean, high_mean = sum(head) / n, (sum(head) + n - k) / n
        reachable = low_mean <= hi + 1e-9 and high_mean >= lo - 1e-9
        assert can_still_pass(head, n, "mean_accuracy", lo, hi) == reachable
        if reachable:  # and then a completion that passes exists: the mean moved onto the bounds' overlap
            target = min(max(low_mean, lo), hi)
            fill = (target * n - sum(head)) / (n - k)
            assert filter_group(head + [fill] * (n - k), "mean_accuracy", lo, hi).kept
    assert not can_still_pass([0.0, 0.0], 4, rule="prefix", lower=0.25, upper=0.75)
    assert can_still_pass([0.0, 1.0], 4, rule="prefix", lower=0.25, upper=0.75)
    with pytest.raises(ValueError, match="0 < k < n"):
        can_still_pass([0.0] * 4, 4)


def _cfg(*over):
    return load_config(None, ["rollout.n_samples_per_prompt=4", "rft.train_batch_size=16", "rft.micro_train_batch_size=4",
                              "learner.num_gpus_per_node=1", "rollout.mock.accuracy=0.6", "rollout.mock.per_prompt_spread=0.4", *over])


def _requests(count):
    return [PromptRequest((0, i), f"prompt-{i}", "[]", ["find a apple", "pick up the apple", "find a fridge"][: 1 + i % 3], 4, 1000 + i)
            for i in range(count)]


@pytest.mark.parametrize("rule,bounds", [("feasible", (0.75, 1.0)), ("feasible", (0.25, 0.75)), ("prefix", (0.25, 0.75))])
def test_a_finished_group_gets_the_undivided_groups_decision(rule, bounds):
    lo, hi = bounds
    cfg = _cfg(f"filter.lower={lo}", f"filter.upper={hi}", "filter.partial_group=2", f"filter.partial_rule={rule}")
    full_cfg = _cfg(f"filter.lower={lo}", f"filter.upper={hi}")
    engine, params = MockBackend(cfg.rollout.mock), SamplingParams(max_new_tokens=256)
    reqs = _requests(40)
    whole = GroupScorer(full_cfg).process(engine.generate(reqs, params, 0))
    ref = {g.key: g for g in whole.accepted + whole.rejected}
    scorer = GroupScorer(cfg)
    first = scorer.process(engine.generate([PromptRequest(r.key, r.uid, r.message, r.label, 2, r.seed) for r in reqs], params, 0))
    by_key = {r.key: r for r in reqs}
    rest = engine.generate([PromptRequest(k, by_key[k].uid, by_key[k].message, by_key[k].label, 2, by_key[k].seed, start=2)
                            for k in first.continued], params, 0)
    second = scorer.process(rest)
    assert not scorer.partial  # every continued group was finished
    assert len(first.accepted) == 0 and first.early_dropped == len(first.rejected)
    assert len(first.continued) + len(first.rejected) == len(reqs)
    for g in second.accepted + second.rejected:  # finished: the very samples, decision and advantages of the undivided group
        r = ref[g.key]
        assert [s.index for s in g.samples] == [0, 1, 2, 3]
        assert [s.response_text for s in g.samples] == [s.response_text for s in r.samples]
        assert (g.kept, g.metric) == (r.kept, r.metric)
        assert [s.advantage for s in g.samples] == pytest.approx([s.advantage for s in r.samples])
    kept = {g.key for g in second.accepted}
    lost = {g.key for g in whole.accepted} - kept
    if rule == "feasible":  # exact: the same groups train, and what stopped early could not have passed
        assert not lost and all(not ref[g.key].kept for g in first.rejected)
    else:
        assert lost  # the guess drops groups the filter would have kept: why it is opt-in
    if bounds == (0.75, 1.0):
        assert first.early_dropped > 0  # these bounds let a group be decided from 2 samples


def test_rest_without_its_first_samples_is_an_error():
    cfg = _cfg("filter.partial_group=2")
    engine = MockBackend(cfg.rollout.mock)
    (r,) = _requests(1)
    rest = engine.generate([PromptRequest(r.key, r.uid, r.message, r.label, 2, r.seed, start=2)], SamplingParams(max_new_tokens=64), 0)
    with pytest.raises(ValueError, match="without its first 2"):
        GroupScorer(cfg).process(rest)


def test_partial_group_and_stream_config_errors():
    with pytest.raises(ConfigError, match="'filter.partial_group' \\(4\\) must be below 'rollout.n_samples_per_prompt'"):
        _cfg("filter.partial_group=4")
    with pytest.raises(ConfigError, match="needs 'filter.enabled'=true"):
        _cfg("filter.partial_group=2", "filter.enabled=false")
    with pytest.raises(ConfigError, match="do not combine"):
        _cfg("filter.partial_group=2", "rollout.stream=true")
    with pytest.raises(ConfigError, match="'rft.max_staleness' >= 2"):
        _cfg("rollout.stream=true", "rft.async_rollout=true", "rft.max_staleness=1")
    with pytest.raises(ConfigError, match="'rft.max_staleness' >= 1"):
        _cfg("rollout.stream=true", "rft.max_staleness=0")
    with pytest.raises(ConfigError, match="rollout.stream_depth"):
        _cfg("rollout.stream_depth=0")
    with pytest.raises(ConfigError, match="filter.partial_rule"):
        _cfg("filter.partial_group=2", "filter.partial_rule=guess")
