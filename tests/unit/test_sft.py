"""SFT rows (sharegpt and expert-rendered) and the SFT stage on the tiny VL model."""

import json
import os
import re

import pytest
import torch

from embrl.actions import ActionSpace
from embrl.config import load_config
from embrl.data.sft_expert import build_sft_expert, build_sft_rows
from embrl.data.sft_rows import IGNORE, encode_row, read_sharegpt
from embrl.envs.episode import build_episode
from embrl.models.processor import load_processor
from embrl.models.tiny import build_tiny_model
from embrl.reward import RewardRules, score_response
from tests.conftest import CONFIGS, SUBSET_TRAIN


@pytest.fixture(scope="module")
def vl_model(tmp_path_factory):
    d = tmp_path_factory.mktemp("vl")
    build_tiny_model("qwen2_5_vl", str(d), load_config(None).model.tiny, SUBSET_TRAIN)
    return str(d)


@pytest.fixture(scope="module")
def expert_rows(tmp_path_factory):
    d = tmp_path_factory.mktemp("sft")
    stats = build_sft_expert(SUBSET_TRAIN, str(d), load_config(None), progress=False)
    return str(d), stats


def test_every_expert_target_scores_the_maximum_format_reward(expert_rows):
    path, stats = expert_rows
    rows, errors = read_sharegpt(path)
    # every trajectory gives a row except those whose ALFRED plan stops before the goal (they would teach wrong plans)
    assert stats["rows"] == len(rows) == 280 - stats["skipped"] and stats["skipped"] <= 3 and not errors and len(stats["task_types"]) == 7
    recs = {f"{r['task_dir']}/{r['trial']}": r for r in map(json.loads, open(SUBSET_TRAIN))}
    for row in rows:
        env = build_episode(recs[row["task_id"]]).make_env(render=False)
        space: ActionSpace = env.action_space
        target = row["messages"][1]["content"]
        s = score_response(target, [], space.as_map(), RewardRules())
        assert s.format_reward == pytest.approx(0.5) and s.reason == "ok", row["task_id"]
        plan = json.loads(target)["executable_plan"]
        for item in plan:  # the plan is the expert's, and it solves the episode
            if env.step(item["action_id"])[2]:
                break
        assert env.success, row["task_id"]
        assert json.loads(target)["language_plan"] and os.path.isfile(row["images"][0])


def test_labels_cover_assistant_tokens_only(expert_rows, vl_model):
    path, _ = expert_rows
    rows, _ = read_sharegpt(path)
    proc = load_processor(vl_model)
    ex = encode_row(rows[0], proc, 8192, "truncate")
    labelled = proc.tokenizer.decode([t for t, lab in zip(ex.input_ids, ex.labels) if lab != IGNORE])
    assert labelled.startswith('{"reasoning_and_reflection"') and labelled.endswith("<|im_end|>\n")
    assert "You are a robot" not in labelled
    pad = proc.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert ex.input_ids.count(pad) > 0 and all(lab == IGNORE for t, lab in zip(ex.input_ids, ex.labels) if t == pad)
    assert encode_row(rows[0], proc, 100, "drop") is None
    assert encode_row(rows[0], proc, 100, "truncate") is None  # truncation would cut the image: unusable


def test_sharegpt_errors_are_reported_by_line(tmp_path):
    f = tmp_path / "rows.jsonl"
    good = {"messages": [{"role": "user", "content": "hi"}, {"role": "assistant", "content": "{}"}], "images": []}
    f.write_text("\n".join([json.dumps(good), "{bad", json.dumps({"messages": [{"role": "user", "content": "<image>x"}], "images": []}),
                            json.dumps({"images": []})]) + "\n")
    rows, errors = read_sharegpt(str(f))
    assert len(rows) == 1
    assert any(":2: not JSON" in e for e in errors) and any(":3: 1 '<image>' markers but 0 images" in e for e in errors)
    assert any(":4: missing field 'messages'" in e for e in errors)


@pytest.mark.slow
def test_sft_lowers_loss_keeps_frozen_weights_and_saves_a_checkpoint(expert_rows, vl_model, tmp_path):
    from safetensors.torch import load_file

    from embrl.sft import run_sft

    path, _ = expert_rows
    cfg = load_config(os.path.join(CONFIGS, "sft_dry_run.yaml"), [
        f"model.path={vl_model}", f"sft.dataset={path}", f"sft.output_dir={tmp_path}/out", "sft.max_samples=6", "sft.num_train_epochs=8",
        "sft.per_device_batch_size=2", "sft.grad_accum_steps=1", "sft.learning_rate=3e-3", "sft.eval_fraction=0.0", "sft.warmup_ratio=0.0"])
    res = run_sft(cfg, progress=False)
    assert res["last_loss"] < 0.6 * res["first_loss"], res
    before = load_file(os.path.join(vl_model, "model.safetensors"))
    after = load_file(os.path.join(res["model"], "model.safetensors"))
    frozen = [k for k in before if ".visual." in k or k.startswith("visual.") or "model.visual" in k]
    assert frozen and all(torch.equal(before[k], after[k]) for k in frozen)  # vision tower and projector bit-identical
    assert any(not torch.equal(before[k], after[k]) for k in before if k not in frozen)
    assert os.path.isfile(os.path.join(res["model"], "preprocessor_config.json")) and os.path.isfile(os.path.join(res["model"], "tokenizer.json"))


def test_unmasked_right_padded_batch_gives_the_masked_loss(expert_rows, vl_model):
    from embrl.learner.policy import PolicyLearner
    from embrl.learner.prefix import forward_logits
    from embrl.sft import _learner_cfg

    path, _ = expert_rows
    rows, _ = read_sharegpt(path)
    cfg = load_config(os.path.join(CONFIGS, "sft_dry_run.yaml"), [f"model.path={vl_model}"])
    learner = PolicyLearner(vl_model, _learner_cfg(cfg))
    examples = [encode_row(r, learner.proc, 8192, "truncate") for r in rows[:3]]
    assert len({len(ex.input_ids) for ex in examples}) == 3  # different lengths: the batch is padded

    def loss(keep_mask):
        batch, labels, start = learner._sft_batch(examples, keep_mask=keep_mask)
        assert ("attention_mask" in batch) == keep_mask
        logits = forward_logits(learner.model, batch, "cpu", start)
        return torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1), ignore_index=IGNORE)

    with torch.no_grad():
        assert float(loss(False)) == pytest.approx(float(loss(True)), rel=1e-5)


def test_replan_rows_continue_the_expert_plan_after_a_failed_action(tmp_path):
    import re

    cfg = load_config(None, ["data.sft_replan_rows=2", "data.render_observations=false", "data.sft_target=compact"])
    stats = build_sft_expert(SUBSET_TRAIN, str(tmp_path), cfg, progress=False)
    rows, _ = read_sharegpt(str(tmp_path))
    replans = [r for r in rows if "replan_from" in r]
    assert stats["replan_rows"] == len(replans) and len(replans) >= 1.8 * (len(rows) - len(replans))  # ~2 per trajectory
    recs = {f"{r['task_dir']}/{r['trial']}": r for r in map(json.loads, open(SUBSET_TRAIN))}
    failed = 0
    for row in replans[:60]:
        ep = build_episode(recs[row["task_id"]])
        k = row["replan_from"]
        prompt, target = row["messages"][0]["content"], row["messages"][1]["content"]
        steps = re.findall(r"^Step (\d+), action id (\d+), (.*), env feedback: (.*)$", prompt, re.M)
        env = ep.make_env(render=False)
        space = env.action_space
        assert [int(s[1]) for s in steps[:k]] == [space.id_of(a) for a in ep.expert_actions[:k]]  # the expert's first k steps
        failed += len(steps) == k + 1 and "invalid" in steps[-1][3].lower()
        assert score_response(target, [], space.as_map(), RewardRules()).format_reward == pytest.approx(0.5)
        for a in ep.expert_actions[:k]:
            env.step(a)
        if len(steps) == k + 1:
            env.step(int(steps[-1][1]))  # the failed action: it must change nothing the plan depends on
        for item in json.loads(target)["executable_plan"]:
            if env.step(item["action_id"])[2]:
                break
        assert env.success, (row["task_id"], k)
    assert failed >= 50  # nearly every replan row shows a failed action and its feedback


def test_step_rows_are_the_rft_per_step_prompts_answered_by_the_rest_of_the_expert_plan(tmp_path):
    """data.sft_step_rows: the history holds the expert's first k actions, all succeeded, as an RFT per-step prompt
    shows them; with every k drawn, the step rows' prompts are the RFT prompts past step 0 (same text, both ways),
    and each row's plan is that prompt's label. The replan rows stay as they were."""
    from embrl.data.rft_dataset import build_rft_samples

    src = tmp_path / "eight.jsonl"
    src.write_text("".join([line for line in open(SUBSET_TRAIN) if line.strip()][::35]))
    over = ["data.render_observations=false", "data.sft_target=compact", "data.sft_plan_order=name_first", "data.prompt_actions=scene",
            "data.sft_replan_rows=1"]
    rows, stats = build_sft_rows(str(src), str(tmp_path / "s"), load_config(None, over + ["data.sft_step_rows=99"]), progress=False)
    steps = [r for r in rows if "step_from" in r]
    firsts = [r for r in rows if "step_from" not in r and "replan_from" not in r]
    assert len(firsts) == 8 and stats["step_rows"] == len(steps) > 8
    by_prompt = {r["messages"][0]["content"]: r for r in steps + firsts}  # an ALFRED step may start no EB action: its history is empty
    rcfg = load_config(None, over + ["data.action_space=eb_alfred", "data.prompt_template=eb_alfred"])
    samples, _ = build_rft_samples(str(src), rcfg, progress=False)
    later = [s for s in samples if s["step"] > 0]
    assert sum(len(s["history"]) > 0 for s in later) >= 8
    # where RFT asks and nowhere else (ALFRED steps that expand to several actions are not split)
    assert {r["messages"][0]["content"] for r in steps} == {json.loads(s["message"])[0]["content"][-1]["text"] for s in later if s["history"]}
    for s in later:
        row = by_prompt[json.loads(s["message"])[0]["content"][-1]["text"]]
        assert row["task_id"] == s["task_id"] and row.get("step_from", 0) == len(s["history"])
        assert [it["action_name"] for it in json.loads(row["messages"][1]["content"])["executable_plan"]] == list(s["label"])
    for r in steps:
        history = re.findall(r"^Step (\d+), action id \d+, .*, env feedback: (.*)$", r["messages"][0]["content"], re.M)
        assert [int(h[0]) for h in history] == list(range(r["step_from"])) and all("successfully" in h[1] for h in history)
    without, _ = build_sft_rows(str(src), str(tmp_path / "n"), load_config(None, over), progress=False)
    assert without == [r for r in rows if "step_from" not in r]


def test_the_removed_first_plan_repeats_key_is_refused_by_name():
    """data.sft_first_plan_repeats (measured harmful, docs/results/repro_smol_first_plan_repeats_20261221) is gone: a
    preset still naming it stops with the unknown key, not silently."""
    with pytest.raises(Exception, match="sft_first_plan_repeats"):
        load_config(None, ["data.sft_first_plan_repeats=2"])


def test_eval_split_keeps_identical_rows_on_one_side():
    """Identical rows are never split between the held-out and the training rows; without them the split is the
    plain shuffle's."""
    import random

    from embrl.data.sft_rows import SFTExample
    from embrl.sft import split_eval

    rows = [SFTExample([1, i], [IGNORE, i], [], f"r{i}") for i in range(40)]
    copies = rows + [SFTExample([1, i], [IGNORE, i], [], f"c{i}") for i in range(0, 40, 2) for _ in range(2)]
    for seed in range(5):
        held, train = split_eval(copies, 0.2, random.Random(seed))
        assert len(held) + len(train) == len(copies) and len(held) >= int(0.2 * len(copies))
        assert not {ex.input_ids[1] for ex in held} & {ex.input_ids[1] for ex in train}
    plain = list(rows)
    random.Random(3).shuffle(plain)
    assert split_eval(rows, 0.25, random.Random(3)) == (plain[:10], plain[10:])
    assert split_eval(rows, 0.0, random.Random(3)) == ([], plain)


def test_name_first_rows_hold_the_same_plans_and_score_the_same(tmp_path):
    """data.sft_plan_order=name_first: every step writes its name, then its id; the plans, the reward and what the
    evaluation executes are those of EmbodiedBench's id-first rows."""
    from embrl.evaluation.protocol import plan_ids

    rows = {}
    for order in ("id_first", "name_first"):
        cfg = load_config(None, ["data.sft_replan_rows=1", "data.render_observations=false", "data.sft_target=compact",
                                 f"data.sft_plan_order={order}"])
        build_sft_expert(SUBSET_TRAIN, str(tmp_path / order), cfg, progress=False)
        rows[order] = read_sharegpt(str(tmp_path / order))[0]
    assert len(rows["id_first"]) == len(rows["name_first"]) > 500
    recs = {f"{r['task_dir']}/{r['trial']}": r for r in map(json.loads, open(SUBSET_TRAIN))}
    for a, b in zip(rows["id_first"], rows["name_first"]):
        ta, tb = a["messages"][1]["content"], b["messages"][1]["content"]
        assert a["messages"][0] == b["messages"][0] and ta != tb
        pa, pb = json.loads(ta)["executable_plan"], json.loads(tb)["executable_plan"]
        assert [list(s) for s in pa] == [["action_id", "action_name"]] * len(pa)
        assert [list(s) for s in pb] == [["action_name", "action_id"]] * len(pb) and pa == pb
        space = build_episode(recs[a["task_id"]]).make_env(render=False).action_space
        gold = [s["action_name"] for s in pa]
        sa, sb = (score_response(t, gold, space.as_map(), RewardRules()) for t in (ta, tb))
        assert (sa.format_reward, sa.accuracy_reward, sa.reason) == (sb.format_reward, sb.accuracy_reward, sb.reason) == (0.5, 1.0, "ok")
        assert plan_ids(ta, len(space)) == plan_ids(tb, len(space)) == [s["action_id"] for s in pa]


def test_sft_resume_continues_the_uninterrupted_run(expert_rows, vl_model, tmp_path):
    from safetensors.torch import load_file

    from embrl.sft import run_sft

    path, _ = expert_rows
    common = [f"model.path={vl_model}", f"sft.dataset={path}", "sft.max_samples=6", "sft.num_train_epochs=2", "sft.per_device_batch_size=2",
              "sft.grad_accum_steps=1", "sft.learning_rate=3e-3", "sft.eval_fraction=0.0", "sft.warmup_ratio=0.0"]
    full = run_sft(load_config(os.path.join(CONFIGS, "sft_dry_run.yaml"), common + [f"sft.output_dir={tmp_path}/a"]), progress=False)
    run_sft(load_config(os.path.join(CONFIGS, "sft_dry_run.yaml"), common + [f"sft.output_dir={tmp_path}/b", "sft.save_steps=3"]), progress=False)
    assert os.path.isfile(os.path.join(tmp_path, "b", "checkpoints", "step_000003", "COMPLETE"))
    resumed = run_sft(load_config(os.path.join(CONFIGS, "sft_dry_run.yaml"), common + [f"sft.output_dir={tmp_path}/b", "sft.resume=auto"]),
                      progress=False)
    assert full["steps"] == resumed["steps"] == 6 and resumed["resumed_from"].endswith("step_000003")
    assert len(resumed["losses"]) == 3 and resumed["losses"] == pytest.approx(full["losses"][3:], rel=1e-5)
    a = load_file(os.path.join(full["model"], "model.safetensors"))
    b = load_file(os.path.join(resumed["model"], "model.safetensors"))
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)


def test_prompt_grouped_windows_keep_a_trajectorys_rows_together_and_its_micro_batches_share_the_prompt():
    import random

    from embrl.data.sft_rows import SFTExample
    from embrl.learner.prefix import shared_prefix_len
    from embrl.sft import epoch_batches, prefix_micro_batches, steps_per_epoch

    rng = random.Random(0)
    scenes = [[rng.randrange(50, 900) for _ in range(100)] for _ in range(6)]  # six openings
    train, traj_of = [], []
    for t in range(24):  # a trajectory's rows (first plan, replan, step rows) share scene + instruction, part at the history
        instruction = [rng.randrange(50, 900) for _ in range(250)]
        for _ in range(1 + t % 4):
            prompt = [1] + scenes[t % 6] + instruction + [rng.randrange(50, 900) for _ in range(rng.randrange(5, 20))]
            target = [rng.randrange(50, 900) for _ in range(8)]
            train.append(SFTExample(prompt + target, [IGNORE] * len(prompt) + target, [], f"r{len(train)}"))
            traj_of.append(t)
    plain, grouped = (epoch_batches(train, 8, random.Random(1), g) for g in (False, True))
    for windows in (plain, grouped):  # every row once per epoch, at most 8 per step
        assert sorted(j for w in windows for j in w) == list(range(len(train)))
        assert max(len(w) for w in windows) <= 8

    def split_trajectories(windows):
        where = {}
        for n, w in enumerate(windows):
            for j in w:
                where.setdefault(traj_of[j], set()).add(n)
        return sum(len(v) > 1 for v in where.values())

    assert split_trajectories(grouped) == 0 and split_trajectories(plain) > 0
    for w in grouped:
        micro = prefix_micro_batches([train[j] for j in w], 4)
        assert sum(len(m) for m in micro) == len(w)
        for m in micro:  # one trajectory per micro-batch, so its scene and instruction run once
            ids = {traj_of[int(ex.source[1:])] for ex in m}
            assert len(ids) == 1
            if len(m) > 1:
                assert shared_prefix_len(torch.tensor([ex.input_ids[:351] for ex in m])) == 351
        assert len(micro) == len({traj_of[j] for j in w})
    assert len(grouped) >= steps_per_epoch(train, 8, False) and steps_per_epoch(train, 8, True) >= len(train) // 8
    again = epoch_batches(train, 8, random.Random(1), True)
    assert again == grouped  # seeded: a resumed run replays the same windows
    assert epoch_batches(train, 8, random.Random(2), True) != grouped


def test_user_turns_cut_at_the_marker_keep_images_and_targets():
    from embrl.sft import cut_user_turns

    row = {"messages": [{"role": "user", "content": "<image>## long rules ... action list\n## Now the human instruction is: put a mug away"},
                        {"role": "assistant", "content": '{"executable_plan": []}'}], "images": ["a.png"], "source": "x:1"}
    cut = cut_user_turns(row, "## Now the human instruction is:")
    assert cut["messages"][0]["content"] == "<image>## Now the human instruction is: put a mug away"
    assert cut["messages"][1] == row["messages"][1] and cut["images"] == ["a.png"]
    assert cut_user_turns(row, "no such marker")["messages"] == row["messages"]
