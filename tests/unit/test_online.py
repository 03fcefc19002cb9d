"""Online multi-turn RFT without Ray (`pytest -k online`): the trajectory's token layout and loss mask (gradients),
the multi-turn loss as the sum of its turns, the overlong policies, the online reward and filter, the version
invariant, and the episode loop against the mock engine."""

import pytest
import torch

from embrl.config import ConfigError, load_config
from embrl.learner.batching import collate, trained_tokens
from embrl.loss import policy_loss, token_logprobs
from embrl.multiturn import Turn, check_context, split_turns, trajectory_sample, trajectory_tokens, turn_spans
from embrl.online import EpisodeRunner, Limits, check_inputs, load_task_records, online_reward
from embrl.reward_filter import GroupScorer
from embrl.samples import Group, PromptRequest, Sample, SamplingParams
from tests.conftest import SUBSET_TRAIN


@pytest.fixture(scope="module")
def tiny_lm():
    from transformers import Qwen2Config, Qwen2ForCausalLM

    torch.manual_seed(0)
    cfg = Qwen2Config(vocab_size=64, hidden_size=32, num_hidden_layers=2, num_attention_heads=2, num_key_value_heads=1,
                      intermediate_size=64, max_position_embeddings=256)
    return Qwen2ForCausalLM(cfg).eval()


@pytest.fixture(scope="module")
def tok(tmp_path_factory):
    from embrl.models.tiny import train_tokenizer

    return train_tokenizer(str(tmp_path_factory.mktemp("tok")), 1024, SUBSET_TRAIN, 20)


def _traj(prompt=(1, 2, 3, 4), t1=(10, 11, 12), fb=(40, 41), t2=(20, 21, 22, 23, 24), version=0, adv=0.7):
    turns = [Turn(list(t1), [-0.5] * len(t1), "a", version, 0, feedback_ids=list(fb)),
             Turn(list(t2), [-0.6] * len(t2), "b", version, 0)]
    s = trajectory_sample((0, 0), "task", 0, list(prompt), turns, [], {"success": 1.0, "progress": 1.0})
    s.advantage = adv
    return s


def test_online_trajectory_layout_mask_and_spans():
    s = _traj()
    assert s.response_ids == [10, 11, 12, 40, 41, 20, 21, 22, 23, 24]
    assert s.loss_mask == [1, 1, 1, 0, 0, 1, 1, 1, 1, 1]
    assert s.engine_logprobs == [-0.5] * 3 + [0.0] * 2 + [-0.6] * 5
    assert turn_spans(s.loss_mask) == [(0, 3), (5, 10)] and trained_tokens(s) == 8
    # the last turn's feedback is never appended: nothing is generated after it
    ids, mask, _ = trajectory_tokens([Turn([5], [], "x", 0, 0, feedback_ids=[9, 9])])
    assert ids == [5] and mask == [1]
    batch = collate([s], None, 0, keep_mask=True)
    # position t predicts token t + 1: the prompt's 4 tokens put the first planner token at position 3
    assert batch["response_mask"][0].tolist() == [False] * 3 + [bool(m) for m in s.loss_mask]


def _loss(model, samples, agg, denom, old_shift=0.0, grad_logits=False):
    batch = collate(samples, None, 0)
    logits = model(input_ids=batch["input_ids"]).logits[:, :-1]
    if grad_logits:
        logits.retain_grad()
    logp = token_logprobs(logits, batch["input_ids"][:, 1:])
    old = (logp.detach() + old_shift)
    adv = torch.tensor([s.advantage for s in samples])
    loss, _ = policy_loss(logp, old, adv, batch["response_mask"], agg=agg, denominator=denom)
    return loss, logits, batch


def test_online_no_prompt_or_feedback_token_gets_gradient(tiny_lm):
    s = _traj()
    loss, logits, batch = _loss(tiny_lm, [s], "token-mean", None, old_shift=0.05, grad_logits=True)
    loss.backward()
    per_pos = logits.grad[0].abs().sum(-1)  # the gradient reaching each position's logits
    # planner positions from the layout itself (position t predicts token t + 1), not from the collated mask
    mask = torch.tensor([False] * (len(s.prompt_ids) - 1) + [bool(m) for m in s.loss_mask])
    assert bool((per_pos[~mask] == 0).all()), "a prompt or feedback position got gradient"
    assert bool((per_pos[mask] > 0).all()), "a planner token got none"
    tiny_lm.zero_grad()


@pytest.mark.parametrize("agg", ["token-mean", "seq-mean-token-mean"])
def test_online_multiturn_loss_equals_sum_over_turns(tiny_lm, agg):
    """The trajectory's loss = the sum of its turns scored as separate single-turn samples (turn k's prompt =
    everything before it), with the single-turn path's global denominators: token-mean divides by every trained
    token of the round; seq-mean-token-mean counts the trajectory as one sequence, i.e. its turns share its token mean."""
    a, b = _traj(), _traj(prompt=(1, 2, 5), t1=(13, 14), fb=(42, 43, 44), t2=(25, 26, 27), adv=-0.4)
    n_tok = trained_tokens(a) + trained_tokens(b)
    denom = n_tok if agg == "token-mean" else 2
    whole, _, _ = _loss(tiny_lm, [a, b], agg, denom, old_shift=0.1)
    g_whole = torch.autograd.grad(whole, list(tiny_lm.parameters()))
    parts = 0.0
    for traj in (a, b):
        for turn in split_turns(traj):
            # token-mean: the same global token count; seq-mean: each turn's tokens over its trajectory's count
            d = n_tok if agg == "token-mean" else 2 * trained_tokens(traj)
            part, _, _ = _loss(tiny_lm, [turn], "token-mean", d, old_shift=0.1)
            parts = parts + part
    g_parts = torch.autograd.grad(parts, list(tiny_lm.parameters()))
    assert float(whole.detach()) == pytest.approx(float(parts.detach()), rel=1e-5, abs=1e-7) and abs(float(whole.detach())) > 1e-4
    for x, y in zip(g_whole, g_parts):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-6)


def test_online_context_policies():
    assert check_context(10, 10, "error", "w") == "ok"
    assert check_context(11, 10, "drop", "w") == "drop" and check_context(11, 10, "truncate", "w") == "stop"
    with pytest.raises(ValueError, match="data.prompt_max_len"):
        check_context(11, 10, "error", "task t episode 0 turn 2")


def test_online_reward_filter_and_advantages():
    cfg = load_config(None, ["reward.mode=online", "reward.progress_weight=0.5", "reward.turn_format_weight=1.0",
                             "filter.lower=0.1", "filter.upper=0.9", "data.action_space=eb_alfred"])
    assert online_reward({"success": 0.0, "progress": 0.5, "turn_format_rewards": [0.5, 0.0]}, 0.5, 1.0) == (0.5, 0.0, 0.25)

    def group(uid, outcomes):
        samples = [Sample((0, uid), uid, i, [1], [2], "", [-1.0], 3, 0, [], loss_mask=[1],
                          episode={"success": s, "progress": p, "turn_format_rewards": [0.5]}) for i, (s, p) in enumerate(outcomes)]
        return Group((0, uid), uid, samples)

    all_fail, all_win, mixed = group("f", [(0, 0.5), (0, 0.0)]), group("w", [(1, 1), (1, 1)]), group("m", [(1, 1), (0, 0.5), (0, 0)])
    batch = GroupScorer(cfg).process([all_fail, all_win, mixed])
    assert [g.uid for g in batch.accepted] == ["m"] and {g.uid for g in batch.rejected} == {"f", "w"}
    assert [s.reward for s in mixed.samples] == [1.0 + 0.5 + 0.5, 0.25 + 0.5, 0.5]
    adv = [s.advantage for s in mixed.samples]
    assert adv[0] > 0 > adv[2] and sum(adv) == pytest.approx(0.0, abs=1e-9)
    assert batch.reasons == {"success": 3, "failure": 4}


def test_online_version_invariant():
    with pytest.raises(ValueError, match="mixes policy versions"):
        trajectory_sample((0,), "t", 0, [1], [Turn([2], [], "", 0, 0, feedback_ids=[3]), Turn([4], [], "", 1, 0)], [])


def test_online_config_rules():
    with pytest.raises(ConfigError, match="async_rollout"):
        load_config(None, ["reward.mode=online", "rft.async_rollout=true"])
    with pytest.raises(ConfigError, match="reward.mode"):
        load_config(None, ["reward.mode=both"])
    with pytest.raises(ConfigError, match="online.src"):  # the training run's input, checked when it starts
        check_inputs(load_config(None, ["reward.mode=online", "online.src=/nonexistent.jsonl"]))
    for over in (["experimental.partial_group=2"], ["experimental.stream=true", "rft.max_staleness=1"]):
        with pytest.raises(ConfigError, match="offline-only"):
            load_config(None, ["reward.mode=online", "rollout.n_samples_per_prompt=4", *over])


def test_online_first_prompt_is_the_sft_rows_under_embodiedbench_prompt_files(tok, tmp_path):
    """data.prompt_dir (EmbodiedBench's prompt files): an online episode starts from the prompt the SFT rows trained
    on and `embrl eval` shows, character for character, encoded through the policy's chat template; without them
    it is embrl's template. online.protocol must then be embodiedbench (its per-scene ids)."""
    import json

    from actors.online_rollout import online_rows
    from embrl.data.sft_expert import build_sft_rows
    from embrl.models.processor import chat_text
    from embrl.prompts import user_message
    from tests.unit.test_eval import write_prompt_files

    p = write_prompt_files(tmp_path / "p", examples=[f"Human instruction: ex{i}.\nOutput: {{}}" for i in range(3)])
    over = ["reward.mode=online", f"data.src={SUBSET_TRAIN}", "online.max_tasks=3", "data.protocol=embodiedbench", f"data.prompt_dir={p}",
            "data.n_shot=2", "data.render_observations=false"]
    cfg = load_config(None, over)
    rows, tasks = online_rows(cfg)
    sft = {r["task_id"]: r["messages"][0]["content"] for r in build_sft_rows(SUBSET_TRAIN, str(tmp_path / "sft"), cfg, progress=False)[0]
           if "replan_from" not in r}
    runner = EpisodeRunner(tok, tasks["episodes"], Limits(prompt_max_len=20000), tasks["template"], tasks["examples"], tasks["eb_prompt"],
                           tasks["prompt_actions"])
    firsts = []
    for row in rows:
        _, gen = _mock(tok, accuracy=0.0, per_prompt_spread=0.0, format_error_rate=1.0)
        seen = []
        runner.run_group(PromptRequest((0, 0), row["id"], "", [], 1, 5), lambda reqs: (seen.append(reqs[0].prompt_ids), gen(reqs))[1])
        want = tok(chat_text(tok, json.loads(json.dumps(user_message(sft[row["id"]], None))), vl=False), add_special_tokens=False)["input_ids"]
        assert seen[0] == want and sft[row["id"]].count("## Task Execution Example ") == 2
        firsts.append(seen[0])
    plain = EpisodeRunner(tok, tasks["episodes"], Limits(prompt_max_len=20000))
    assert plain._prompt_ids(_state(plain, rows[0]["id"])) != firsts[0]  # embrl's template is other text
    with pytest.raises(ConfigError, match="'online.protocol'=embodiedbench"):
        load_config(None, over + ["online.protocol=embrl_v0"])
    # embrl's template with data.prompt_actions=scene (the CPU prompt): the scene's own actions, as in the SFT rows
    # and data.action_list_order=name_first: the same list, each name before its id, in both
    v0 = load_config(None, ["reward.mode=online", f"data.src={SUBSET_TRAIN}", "online.max_tasks=3", "online.protocol=embrl_v0",
                            "data.prompt_actions=scene", "data.action_list_order=name_first", "data.render_observations=false"])
    rows, tasks = online_rows(v0)
    sft = {r["task_id"]: r["messages"][0]["content"] for r in build_sft_rows(SUBSET_TRAIN, str(tmp_path / "sft_v0"), v0, progress=False)[0]
           if "replan_from" not in r}
    runner = EpisodeRunner(tok, tasks["episodes"], Limits(protocol="embrl_v0", prompt_max_len=20000), tasks["template"], tasks["examples"],
                           tasks["eb_prompt"], tasks["prompt_actions"], tasks["list_order"])
    assert "put down the object in hand: action id " in next(iter(sft.values()))
    full = EpisodeRunner(tok, tasks["episodes"], Limits(protocol="embrl_v0", prompt_max_len=20000))
    for row in rows:
        st = _state(runner, row["id"])
        want = tok(chat_text(tok, json.loads(json.dumps(user_message(sft[row["id"]], None))), vl=False), add_special_tokens=False)["input_ids"]
        got = runner._prompt_ids(st)
        assert got == want and len(got) < len(full._prompt_ids(_state(full, row["id"])))  # fewer actions than the full list


def _runner(tok, **limits):
    _, recs, _ = load_task_records(SUBSET_TRAIN, 2, "embodiedbench")
    return EpisodeRunner(tok, recs, Limits(**limits)), sorted(recs)


def _mock(tok, **mock):
    from embrl.rollout.mock import MockBackend

    cfg = load_config(None, [f"rollout.mock.{k}={v}" for k, v in mock.items()])
    m = MockBackend(cfg.rollout.mock, tok)
    return m, lambda reqs: m.generate(reqs, SamplingParams(1.0, 1.0, -1, 200), 0)


def test_online_episode_loop_against_the_mock(tok):
    """A group of episodes through the protocol: every trajectory's context is exactly what the engine was given
    (prompt + earlier turns + feedback), outcomes are the environment's, and a rerun is identical (seeded)."""
    runner, uids = _runner(tok, prompt_max_len=20000)
    mock, gen = _mock(tok, accuracy=0.8, per_prompt_spread=0.0, format_error_rate=0.2)
    seen = []

    def recording(reqs):
        seen.extend(r.prompt_ids for r in reqs)
        return gen(reqs)

    req = PromptRequest((0, 0), uids[0], "", [], 6, 11)
    g, stats = runner.run_group(req, recording)
    assert len(g.samples) == 6 and stats["turns"] == len(seen) == sum(s.episode["planner_steps"] for s in g.samples)
    assert {s.policy_version for s in g.samples} == {0}
    contexts = []
    for s in g.samples:  # each turn's context is a prefix of the trajectory, ending where the turn starts
        for a, _ in turn_spans(s.loss_mask):
            contexts.append(s.prompt_ids + s.response_ids[:a])
    assert sorted(map(tuple, contexts)) == sorted(map(tuple, seen))
    assert any(s.episode["planner_steps"] > 1 for s in g.samples), "no episode replanned: the test shows nothing"
    assert any(s.episode["success"] for s in g.samples)
    again, _ = runner.run_group(req, gen)
    assert [s.response_ids for s in again.samples] == [s.response_ids for s in g.samples]


@pytest.mark.parametrize("policy", ["truncate", "drop", "error"])
def test_online_overlong_trajectories_follow_the_policy(tok, policy):
    probe, uids = _runner(tok, prompt_max_len=20000)
    _, gen = _mock(tok, accuracy=0.3, per_prompt_spread=0.0, format_error_rate=0.3)
    prompt_len = len(probe._prompt_ids(_state(probe, uids[0])))
    limit = prompt_len + 150  # room for about one turn: a replan does not fit
    runner, _ = _runner(tok, prompt_max_len=limit, overlong=policy)
    req = PromptRequest((0, 0), uids[0], "", [], 4, 3)
    if policy == "error":
        with pytest.raises(ValueError, match="data.prompt_max_len"):
            runner.run_group(req, gen)
        return
    g, stats = runner.run_group(req, gen)
    if policy == "drop":
        assert g is None and stats["dropped"] == 1
        return
    assert any(s.episode["truncated"] for s in g.samples)
    for s in g.samples:
        last_start = turn_spans(s.loss_mask)[-1][0]
        assert len(s.prompt_ids) + last_start <= limit  # no turn was generated from a context over the limit


def _state(runner, uid):
    from embrl.evaluation.protocol import EpisodeState

    ep = runner.episode(uid)
    return EpisodeState("k", "train", ep, ep.make_env(render=False), None, with_image=False, protocol=runner.limits.protocol,
                        prompt_fn=runner.prompt_fn, prompt_actions=runner.prompt_actions, list_order=runner.list_order)


def test_online_trajectories_survive_the_checkpointed_buffer_and_the_feeder_resumes():
    """Resume at the data level: trajectories waiting in the buffer come back with their masks and outcomes, and the
    task feeder goes on from its saved position (the env workers keep nothing between groups)."""
    import json

    from embrl.buffer import GroupBuffer
    from embrl.data.feeder import PromptFeeder

    buf = GroupBuffer()
    buf.add([Group((0, 1), "task", [_traj(), _traj(adv=-0.7)])])
    back = GroupBuffer()
    back.load_state_dict(json.loads(json.dumps(buf.state_dict())))  # what driver_state.json holds
    (g,) = back.pop_round(2)
    assert [s.loss_mask for s in g.samples] == [_traj().loss_mask] * 2 and g.samples[0].episode == {"success": 1.0, "progress": 1.0}
    assert [s.advantage for s in g.samples] == [0.7, -0.7]
    rows, _, _ = load_task_records(SUBSET_TRAIN, 5, "embodiedbench")
    a = PromptFeeder(rows, 2, 2, 4, 0, 1)
    first = [r.uid for r in a.next_batch(0)]
    b = PromptFeeder(rows, 2, 2, 4, 0, 1)
    b.load_state_dict(json.loads(json.dumps(a.state_dict())))
    nxt = b.next_batch(1)
    assert [r.uid for r in nxt] == [r.uid for r in a.next_batch(1)] and not set(first) & {r.uid for r in nxt}


def test_online_hf_engine_continues_exact_contexts_and_the_learner_scores_what_it_sampled(tok, tmp_path):
    """The hf engine continues each turn from the trajectory's exact token ids, so the learner's log-probs of the
    planner tokens (one pass over the whole trajectory) are the engine's, and every turn's context is a prefix of it."""
    from transformers import Qwen2Config, Qwen2ForCausalLM

    from embrl.rollout.hf import HFBackend

    torch.manual_seed(0)
    model = Qwen2ForCausalLM(Qwen2Config(vocab_size=len(tok), hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                         num_key_value_heads=1, intermediate_size=64, max_position_embeddings=8192,
                                         eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id))
    model.save_pretrained(tmp_path)
    tok.save_pretrained(tmp_path)
    hf = HFBackend(str(tmp_path), load_config(None, ["model.kind=qwen2"]).model)
    runner, uids = _runner(tok, prompt_max_len=20000, max_invalid=2)
    seen = []

    def gen(reqs):
        seen.extend(r.prompt_ids for r in reqs)
        return hf.generate(reqs, SamplingParams(1.0, 1.0, -1, 12), 0)

    g, _ = runner.run_group(PromptRequest((0, 0), uids[0], "", [], 2, 5), gen)
    ctx = [tuple(s.prompt_ids + s.response_ids[:a]) for s in g.samples for a, _ in turn_spans(s.loss_mask)]
    assert len(ctx) >= 4 and sorted(ctx) == sorted(map(tuple, seen))  # random weights: unreadable plans, replans
    batch = collate(g.samples, None, tok.pad_token_id)
    with torch.no_grad():
        lp = token_logprobs(model(input_ids=batch["input_ids"]).logits[:, :-1], batch["input_ids"][:, 1:],
                            banned=torch.tensor(hf.banned) if hf.banned else None)  # as the learner reads them
    for i, s in enumerate(g.samples):
        p, m = len(s.prompt_ids), torch.tensor(s.loss_mask, dtype=torch.bool)
        mine = lp[i, p - 1: p - 1 + len(s.response_ids)]
        torch.testing.assert_close(mine[m], torch.tensor(s.engine_logprobs)[m], rtol=0, atol=1e-4)


def test_online_eb_habitat_episodes_play_through_the_same_loop(tok):
    """online.domain=eb_habitat: a set generated from the habitat configs (the shipped hand-written fixture families
    here), the EB-Habitat prompt, the same protocol and trajectories."""
    import os

    from embrl.online import load_habitat_episodes
    from tests.conftest import ROOT

    src = os.path.join(ROOT, "tests", "fixtures", "habitat")
    rows, eps, examples = load_habitat_episodes(src, "train", 3, 0)
    assert len(rows) == 3 and all(r["label"] == eps[r["id"]].expert_actions for r in rows)
    runner = EpisodeRunner(tok, eps, Limits(prompt_max_len=20000), "eb_habitat", examples)
    _, gen = _mock(tok, accuracy=0.7, per_prompt_spread=0.0, format_error_rate=0.2)
    g, stats = runner.run_group(PromptRequest((0, 0), rows[0]["id"], "", [], 4, 2), gen)
    assert "navigate to" in tok.decode(g.samples[0].prompt_ids)  # the EB-Habitat action list, not EB-ALFRED's
    assert all(s.loss_mask is not None and s.episode["planner_steps"] >= 1 for s in g.samples) and stats["turns"] >= 4
    assert 0 < sum(s.episode["success"] for s in g.samples)
    cfg = load_config(None, ["reward.mode=online", "online.domain=eb_habitat", f"online.habitat_src={src}"])
    assert cfg.online.habitat_subset == "train"
    check_inputs(cfg)
    with pytest.raises(ConfigError, match="online.habitat_src"):
        check_inputs(load_config(None, ["reward.mode=online", "online.domain=eb_habitat"]))
    with pytest.raises(ConfigError, match="'online.habitat_subset' is 'kitchen'"):
        check_inputs(load_config(None, ["reward.mode=online", "online.domain=eb_habitat", f"online.habitat_src={src}",
                                        "online.habitat_subset=kitchen"]))
