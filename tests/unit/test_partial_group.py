"""experimental.partial_group: the rule that decides after a group's first k samples whether to draw the rest, and the
scorer that puts the two parts together (the decision for a finished group must be the undivided group's)."""

import itertools
import json
import math
import random

import pytest

from embrl.config import ConfigError, load_config
from embrl.experimental.partial_groups import HISTORY_PRIOR, can_still_pass, pass_probability
from embrl.experimental.prompt_history import PromptHistory
from embrl.filter import filter_group
from embrl.reward_filter import GroupScorer
from embrl.rollout.mock import MockBackend
from embrl.samples import PromptRequest, SamplingParams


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


def test_pass_probability_for_full_matches_is_the_binomial_of_the_plug_in_rate():
    # values 0/1: the predictive rate is (prior/2 + earlier full matches + drawn ones) / (prior + weights + k)
    rng = random.Random(1)
    for _ in range(200):
        n = rng.choice([4, 6, 8])
        k = rng.randint(1, n - 1)
        head = [rng.choice([0.0, 1.0, 0.4]) for _ in range(k)]  # 0.4 is a miss for full_match_fraction
        hist = {1.0: rng.uniform(0, 6), 0.0: rng.uniform(0, 6)}
        lo, hi = sorted((rng.choice([0.0, 0.1, 0.25, 0.5, 0.75]), rng.choice([0.5, 0.75, 0.9, 1.0])))
        done = sum(1 for a in head if a == 1.0)
        p = (HISTORY_PRIOR / 2 + hist[1.0] + done) / (HISTORY_PRIOR + hist[1.0] + hist[0.0] + k)
        r = n - k
        want = sum(math.comb(r, j) * p ** j * (1 - p) ** (r - j) for j in range(r + 1) if lo - 1e-9 <= (done + j) / n <= hi + 1e-9)
        assert pass_probability(head, n, hist, "full_match_fraction", lo, hi) == pytest.approx(want, abs=1e-9), (head, hist, lo, hi)


def test_pass_probability_for_mean_accuracy_against_enumeration():
    rng = random.Random(2)
    for _ in range(60):
        n, k = 5, rng.randint(1, 3)
        head = [rng.choice([0.0, 0.25, 0.5, 1.0]) for _ in range(k)]
        hist = {v: rng.uniform(0, 3) for v in rng.sample([0.0, 0.125, 0.5, 0.75, 1.0], 3)}
        lo, hi = sorted((rng.random(), rng.random()))
        w = {0.0: HISTORY_PRIOR / 2, 1.0: HISTORY_PRIOR / 2}
        for v in head:
            w[v] = w.get(v, 0.0) + 1
        for v, x in hist.items():
            w[v] = w.get(v, 0.0) + x
        total = sum(w.values())
        want = 0.0
        for rest in itertools.product(sorted(w), repeat=n - k):  # every completion, weighted by its probability
            if filter_group(head + list(rest), "mean_accuracy", lo, hi).kept:
                want += math.prod(w[v] / total for v in rest)
        assert pass_probability(head, n, hist, "mean_accuracy", lo, hi) == pytest.approx(want, abs=1e-9)
    with pytest.raises(ValueError, match="0 < k < n"):
        pass_probability([1.0] * 4, 4)
    with pytest.raises(ValueError, match="prompt history"):
        pass_probability([1.0], 4, {1.5: 1.0})


def test_history_rule_stops_what_the_history_says_and_never_an_exact_keep():
    # bounds [0.25, 0.75] on 4: two full matches can still pass, so feasible finishes them whatever the past
    kw = dict(lower=0.25, upper=0.75, rule="history", min_pass=0.25)
    assert can_still_pass([1.0, 1.0], 4, history=None, **kw)  # no past: 0.31 >= 0.25
    solved = PromptHistory(0.5)
    solved.record("p", [1.0] * 4)
    assert not can_still_pass([1.0, 1.0], 4, history=solved.get("p"), **kw)  # 0.14
    assert can_still_pass([1.0, 0.0], 4, history=solved.get("p"), **kw)  # 1 of 2: passes surely
    mixed = PromptHistory(0.5)
    mixed.record("p", [1.0, 1.0, 1.0, 0.0])
    assert can_still_pass([1.0, 1.0], 4, history=mixed.get("p"), **kw)
    with pytest.raises(ValueError, match="needs its threshold"):
        can_still_pass([1.0, 1.0], 4, rule="history")
    # every completion passes: finished even at min_pass=1, though the probabilities sum to 1 only up to rounding
    assert all(can_still_pass(head, 8, lower=0.1, upper=0.9, rule="history", history={0.0: 3.0, 1.0: 2.0}, min_pass=1.0)
               for head in ([1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 1.0, 0.0, 1.0]))
    # infeasible groups stop whatever the history and the threshold
    assert not can_still_pass([0.0, 0.0], 4, lower=0.75, upper=1.0, rule="history", history={1.0: 50.0}, min_pass=1e-9)
    for head in itertools.product((0.0, 1.0), repeat=2):
        for lo, hi in ((0.1, 0.9), (0.75, 1.0), (0.25, 0.5)):
            if can_still_pass(list(head), 4, lower=lo, upper=hi, rule="history", history={0.0: 3.0}, min_pass=0.01):
                assert can_still_pass(list(head), 4, lower=lo, upper=hi)


def test_prompt_history_decays_and_survives_a_json_round_trip():
    h = PromptHistory(0.5, "mean_accuracy")
    h.record("a", [0.0, 0.0, 0.5, 1.0])
    h.record("a", [0.0, 0.25])
    assert h.get("a") == {0.0: 2.0, 0.5: 0.5, 1.0: 0.5, 0.25: 1.0}
    full = PromptHistory(1.0)  # full_match_fraction: values are 1 per full match, 0 otherwise
    full.record("b", [1.0, 0.99, 0.3])
    assert full.get("b") == {1.0: 1.0, 0.0: 2.0}
    back = PromptHistory(0.5, "mean_accuracy")
    back.load_state_dict(json.loads(json.dumps(h.state_dict())))
    assert back.get("a") == h.get("a") and back.for_uids(["a", "zzz"]) == {"a": h.get("a")}
    with pytest.raises(ValueError, match="decay"):
        PromptHistory(1.5)
    with pytest.raises(ValueError, match="'filter.metric'=mean_accuracy values; this run has 'filter.metric'=full_match_fraction"):
        PromptHistory(0.5).load_state_dict(h.state_dict())


def test_auto_threshold_is_the_cost_of_finishing_over_the_cost_of_a_kept_group():
    h = PromptHistory(0.5)
    assert h.min_pass(4, 2) == pytest.approx(2 / 8)  # before anything: one kept group per 2n samples
    for i in range(10):  # 40 samples decided, 2 groups kept: (40 + 8) / 3 = 16 samples per kept group
        h.record(f"p{i}", [0.0] * 4, kept=i < 2)
    assert h.min_pass(4, 2) == pytest.approx(2 / 16) and h.min_pass(4, 1) == pytest.approx(3 / 16)
    assert h.min_pass(8, 1) == pytest.approx(7 / ((40 + 16) / 3))
    back = PromptHistory(0.5)
    back.load_state_dict(json.loads(json.dumps(h.state_dict())))
    assert (back.samples, back.kept) == (40, 2) and back.min_pass(4, 2) == h.min_pass(4, 2)
    # a low pass rate (the real run's 2 in 96 groups) makes stopping costly: the threshold falls with it
    weak = PromptHistory(0.5)
    for i in range(96):
        weak.record(f"p{i}", [0.0] * 4, kept=i < 2)
    assert weak.min_pass(4, 2) < 0.02


@pytest.mark.parametrize("rule,bounds", [("feasible", (0.75, 1.0)), ("feasible", (0.25, 0.75)), ("prefix", (0.25, 0.75)),
                                         ("history", (0.25, 0.75))])
def test_a_finished_group_gets_the_undivided_groups_decision(rule, bounds):
    lo, hi = bounds
    cfg = _cfg(f"filter.lower={lo}", f"filter.upper={hi}", "experimental.partial_group=2", f"experimental.partial_rule={rule}")
    full_cfg = _cfg(f"filter.lower={lo}", f"filter.upper={hi}")
    engine, params = MockBackend(cfg.rollout.mock), SamplingParams(max_new_tokens=256)
    reqs = _requests(40)
    whole = GroupScorer(full_cfg).process(engine.generate(reqs, params, 0))
    ref = {g.key: g for g in whole.accepted + whole.rejected}
    scorer = GroupScorer(cfg)
    # history: every prompt's last group was unanimous, all like its undivided group's first sample
    hist = {g.uid: {(1.0 if g.samples[0].accuracy_reward >= 1.0 else 0.0): 4.0} for g in whole.accepted + whole.rejected}
    first_parts = engine.generate([PromptRequest(r.key, r.uid, r.message, r.label, 2, r.seed) for r in reqs], params, 0)
    if rule == "history":  # experimental.partial_min_pass=null (auto): the driver passes the round's threshold
        with pytest.raises(ValueError, match="caller passes the threshold"):
            GroupScorer(_cfg(f"filter.lower={lo}", f"filter.upper={hi}", "experimental.partial_group=2", "experimental.partial_rule=history",
                             "experimental.partial_min_pass=null")).process(first_parts, hist)
    first = scorer.process(first_parts, hist, 0.25) if rule == "history" else scorer.process(first_parts)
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
    elif rule == "prefix":
        assert lost  # the guess drops groups the filter would have kept: why it is opt-in
    else:  # a prediction: it stops groups early (some that would have passed), and only feasible ones are finished
        assert first.early_dropped > 0 and len(first.continued) > 0
    if bounds == (0.75, 1.0):
        assert first.early_dropped > 0  # these bounds let a group be decided from 2 samples


def test_rest_without_its_first_samples_is_an_error():
    cfg = _cfg("experimental.partial_group=2")
    engine = MockBackend(cfg.rollout.mock)
    (r,) = _requests(1)
    rest = engine.generate([PromptRequest(r.key, r.uid, r.message, r.label, 2, r.seed, start=2)], SamplingParams(max_new_tokens=64), 0)
    with pytest.raises(ValueError, match="without its first 2"):
        GroupScorer(cfg).process(rest)


def test_partial_group_and_stream_config_errors():
    with pytest.raises(ConfigError, match="'experimental.partial_group' \\(4\\) must be below 'rollout.n_samples_per_prompt'"):
        _cfg("experimental.partial_group=4")
    with pytest.raises(ConfigError, match="needs 'filter.enabled'=true"):
        _cfg("experimental.partial_group=2", "filter.enabled=false")
    with pytest.raises(ConfigError, match="do not combine"):
        _cfg("experimental.partial_group=2", "experimental.stream=true")
    with pytest.raises(ConfigError, match="'rft.max_staleness' >= 2"):
        _cfg("experimental.stream=true", "rft.async_rollout=true", "rft.max_staleness=1")
    with pytest.raises(ConfigError, match="'rft.max_staleness' >= 1"):
        _cfg("experimental.stream=true", "rft.max_staleness=0")
    for gone in ("rollout.stream=true", "rollout.stream_depth=3", "filter.partial_group=2", "filter.skip_rounds=2", "rollout.dispatch=static"):
        with pytest.raises(ConfigError, match="unknown config key"):  # moved under experimental.* or removed (issue 43)
            _cfg(gone)
    with pytest.raises(ConfigError, match="experimental.partial_rule"):
        _cfg("experimental.partial_group=2", "experimental.partial_rule=guess")
    with pytest.raises(ConfigError, match="'experimental.partial_rule'=history decides partly drawn groups: it needs 'experimental.partial_group'"):
        _cfg("experimental.partial_rule=history")
    with pytest.raises(ConfigError, match="'experimental.partial_min_pass'=0"):
        _cfg("experimental.partial_group=2", "experimental.partial_rule=history", "experimental.partial_min_pass=0")
    with pytest.raises(ConfigError, match="experimental.history_decay"):
        _cfg("experimental.partial_group=2", "experimental.partial_rule=history", "experimental.history_decay=1.5")
