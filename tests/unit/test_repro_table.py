"""The miniature reproduction's results table: means and spreads over seeds per subset (the evaluation's own
pooled "all" row included)."""

import json
import os
import subprocess
import sys

import pytest

from launch.repro import aggregate, markdown
from tests.conftest import ROOT

CONFIG = os.path.join(os.path.dirname(__file__), "..", "..", "configs", "repro_mini.yaml")


def _summ(success, progress, episodes=4, errors=1, fmt=0.4):
    return {"episodes": episodes, "success_rate": success, "progress_rate": progress, "env_steps": 5.0, "planner_output_errors": errors,
            "invalid_action_ratio": 0.5, "format_reward_mean": fmt}


def test_seed_means_spreads_and_pooled_rates():
    results = {"sft": {0: {"base": _summ(0.25, 0.5), "long": _summ(0.0, 0.1, episodes=2, errors=3), "all": _summ(1 / 6, 0.37, episodes=6, errors=4)},
                       1: {"base": _summ(0.75, 0.7), "long": _summ(0.5, 0.3, episodes=2, errors=1), "all": _summ(2 / 3, 0.57, episodes=6, errors=2)}}}
    table = aggregate(results)
    base = table["sft"]["base"]
    assert base["success_rate"] == pytest.approx(0.5) and base["success_rate_std"] == pytest.approx(0.25)
    assert base["progress_rate"] == pytest.approx(0.6) and base["progress_rate_std"] == pytest.approx(0.1)
    assert table["sft"]["long"]["planner_output_errors"] == pytest.approx(2.0) and base["episodes"] == 4
    pooled = table["sft"]["all"]
    assert pooled["episodes"] == 6 and pooled["success_rate"] == pytest.approx((1 / 6 + 2 / 3) / 2)
    assert pooled["success_rate_std"] == pytest.approx(0.25) and pooled["planner_output_errors"] == pytest.approx(3.0)
    md = markdown(table, {"seeds": [0, 1], "shared_sft": True, "rft_action_space": "eb_alfred", "eval_splits": "splits.json"})
    assert "| sft | base | 4 | 0.500 ± 0.250 | 0.600 ± 0.100 | 5.0 | 1.0 | 0.500 | 0.400 |" in md
    assert "| sft | all | 6 | 0.417 ± 0.250 | " in md and "one SFT model for all seeds" in md


def test_a_summary_without_format_metrics_still_renders():
    s = _summ(0.0, 0.0)
    del s["format_reward_mean"], s["invalid_action_ratio"]
    md = markdown(aggregate({"expert": {0: {"base": s}}}), {"seeds": [0], "rft_action_space": "rft225", "eval_splits": None, "eval_src": "x"})
    assert "| expert | base | 1 |" not in md and "| expert | base | 4 | 0.000 ± 0.000 | 0.000 ± 0.000 | 5.0 | 1.0 | - | - |" in md


def test_reuse_keeps_a_seeds_finished_base_and_sft(tmp_path, monkeypatch):
    """repro.reuse: a per-seed base and SFT model already in the out_dir are not trained again; without reuse, or
    with the SFT model missing, they are."""
    import embrl.sft
    import launch.repro as repro
    from launch.repro_config import load_repro_config

    cfg = load_repro_config(None, [])
    calls = []

    def fake_build(cfg, out, seed):
        calls.append(("base", out))
        os.makedirs(out, exist_ok=True)
        open(os.path.join(out, "config.json"), "w").close()
        return out

    def fake_sft(cfg, progress=False):
        out = os.path.join(cfg.sft.output_dir, "model")
        calls.append(("sft", out))
        os.makedirs(out, exist_ok=True)
        open(os.path.join(out, "config.json"), "w").close()
        return {"model": out}

    monkeypatch.setattr(repro, "_build_base", fake_build)
    monkeypatch.setattr(embrl.sft, "run_sft", fake_sft)
    sd = str(tmp_path / "seed0")
    first = repro._base_and_sft(cfg, cfg.repro, str(tmp_path / "data"), sd, 0)
    assert [c[0] for c in calls] == ["base", "sft"]
    cfg.repro.reuse = True
    assert repro._base_and_sft(cfg, cfg.repro, str(tmp_path / "data"), sd, 0) == first and len(calls) == 2
    os.remove(os.path.join(sd, "sft", "model", "config.json"))
    repro._base_and_sft(cfg, cfg.repro, str(tmp_path / "data"), sd, 0)
    assert [c[0] for c in calls] == ["base", "sft", "base", "sft"]


def _both_domains():
    alfred = {"sft": {0: {"base": _summ(0.25, 0.5), "long": _summ(0.0, 0.1, episodes=2), "all": _summ(1 / 6, 0.37, episodes=6)},
                      1: {"base": _summ(0.75, 0.7), "long": _summ(0.5, 0.3, episodes=2), "all": _summ(2 / 3, 0.57, episodes=6)}},
              "base": {0: {"base": _summ(0.0, 0.0), "long": _summ(0.0, 0.0, episodes=2), "all": _summ(0.0, 0.0, episodes=6)}}}
    habitat = {"sft": {0: {"base": _summ(0.0, 0.2, episodes=2), "long_horizon": _summ(0.5, 0.5, episodes=2), "all": _summ(0.25, 0.35)},
                       1: {"base": _summ(0.5, 0.4, episodes=2), "long_horizon": _summ(0.0, 0.1, episodes=2), "all": _summ(0.25, 0.25)}}}
    return aggregate(alfred), aggregate(habitat)


def test_both_domains_side_by_side_with_the_seen_unseen_header():
    """Table 1's layout: a row per model, EB-ALFRED's columns (pooled first) then EB-Habitat's, each cell success ±
    spread / progress ± spread (episodes per seed); a model with no EB-Habitat summary shows '-' there."""
    from launch.repro import side_by_side

    alfred, habitat = _both_domains()
    lines = side_by_side({"eb_alfred": alfred, "eb_habitat": habitat})
    assert lines[0] == "| | EB-ALFRED = in-domain (seen) |  |  | EB-Habitat = out-of-domain (unseen) |  |  |"
    assert lines[2] == "| model | all | base | long | all | base | long_horizon |"
    sft = next(x for x in lines if x.startswith("| sft |"))
    assert sft == ("| sft | 0.417 ± 0.250 / 0.470 ± 0.100 (6) | 0.500 ± 0.250 / 0.600 ± 0.100 (4) | 0.250 ± 0.250 / 0.200 ± 0.100 (2) | "
                   "0.250 ± 0.000 / 0.300 ± 0.050 (4) | 0.250 ± 0.250 / 0.300 ± 0.100 (2) | 0.250 ± 0.250 / 0.300 ± 0.200 (2) |")
    assert next(x for x in lines if x.startswith("| base |")).endswith("(2) | - | - | - |")
    out = {"seeds": [0, 1], "shared_sft": False, "rft_action_space": "eb_alfred", "eval_splits": "splits.json",
           "habitat": {"models": habitat, "src": "hab", "episodes_per_subset": 2, "generator_seed": 0}}
    md = markdown(alfred, out)
    assert "2 episodes per set generated from hab (generator seed 0); no EB-Habitat data in SFT or RFT" in md
    # the detailed per-domain tables follow: EB-ALFRED's rows as before, then EB-Habitat's
    alfred_part, habitat_part = md.split("EB-Habitat = out-of-domain (unseen), per subset:")
    assert "| sft | base | 4 | 0.500 ± 0.250 | 0.600 ± 0.100 | 5.0 | 1.0 | 0.500 | 0.400 |" in alfred_part.split("in-domain (seen), per subset:")[1]
    assert "| sft | long_horizon | 2 | 0.250 ± 0.250 | 0.300 ± 0.200 |" in habitat_part and "| sft | long |" not in habitat_part
    assert "EB-Habitat" not in markdown(alfred, {k: v for k, v in out.items() if k != "habitat"})  # without it: EB-ALFRED only


def test_habitat_config_keys_and_training_paths_kept_out(tmp_path):
    """repro.habitat_src must be habitat configs and may not hold what SFT or RFT read; the per-set count needs it."""
    import launch.repro as repro
    from embrl.config import ConfigError
    from launch.repro_config import check_inputs, load_repro_config

    def load(over):  # the section's checks at every load, its files' when the repro starts
        cfg = load_repro_config(None, over)
        check_inputs(cfg)
        return cfg

    fixture = os.path.join(os.path.dirname(__file__), "..", "fixtures", "habitat")
    cfg = load([f"repro.habitat_src={fixture}", "repro.habitat_episodes_per_subset=3"])
    assert cfg.repro.habitat_episodes_per_subset == 3
    with pytest.raises(ConfigError, match="'repro.habitat_episodes_per_subset' is only used with 'repro.habitat_src'"):
        load_repro_config(None, ["repro.habitat_episodes_per_subset=3"])
    with pytest.raises(ConfigError, match="repro.habitat_episodes_per_subset"):
        load_repro_config(None, [f"repro.habitat_src={fixture}", "repro.habitat_episodes_per_subset=0"])
    with pytest.raises(ConfigError, match="'repro.habitat_src' must be the directory.*not a directory: .*nowhere"):
        load([f"repro.habitat_src={tmp_path / 'nowhere'}"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="'repro.habitat_src'.*instructions.yaml"):
        load([f"repro.habitat_src={tmp_path / 'empty'}"])
    inside = os.path.join(fixture, "instructions.yaml")
    with pytest.raises(ConfigError, match="'data.src' .*instructions.yaml.* is under 'repro.habitat_src'"):
        load([f"repro.habitat_src={fixture}", f"data.src={inside}"])
    with pytest.raises(ConfigError, match="'repro.out_dir' .* is under 'repro.habitat_src'"):
        load([f"repro.habitat_src={fixture}", f"repro.out_dir={fixture}/run"])
    # a link into the configs is the same place
    os.symlink(os.path.abspath(fixture), tmp_path / "link")
    with pytest.raises(ConfigError, match="'repro.extra_src'"):
        load([f"repro.habitat_src={fixture}", f"repro.extra_src={tmp_path / 'link' / 'dataset.yaml'}"])
    # the run's own check of the paths it trains on
    with pytest.raises(ConfigError, match="the repro's extra trajectories .* is under 'repro.habitat_src'"):
        repro._no_habitat_in_training({"SFT trajectories": "data/alfred/x.jsonl", "extra trajectories": inside}, fixture)
    repro._no_habitat_in_training({"SFT trajectories": "data/alfred/x.jsonl", "beside": fixture + "_other/x"}, fixture)


def test_reuse_keeps_a_finished_habitat_evaluation(tmp_path, monkeypatch):
    """repro.reuse reads an EB-Habitat summary back like an EB-ALFRED one; without reuse it evaluates with the
    EB-Habitat settings; a shared greedy model's later seeds copy the first seed's."""
    import embrl.evaluation.runner as runner
    import launch.repro as repro
    from launch.repro_config import load_repro_config

    cfg = load_repro_config(None, ["repro.seeds=[0,1]"])
    seen = []

    def fake_eval(ecfg):
        seen.append((ecfg.eval.domain, ecfg.eval.habitat_src, ecfg.eval.max_episodes, ecfg.eval.out, ecfg.model.path))
        os.makedirs(ecfg.eval.out, exist_ok=True)
        summ = {"summary": {"base": _summ(0.5, 0.5, episodes=ecfg.eval.max_episodes)}}
        with open(os.path.join(ecfg.eval.out, "summary.json"), "w") as f:
            json.dump(summ, f)
        return summ

    monkeypatch.setattr(runner, "evaluate", fake_eval)
    kv = dict(eval__domain="eb_habitat", eval__habitat_src="hab", eval__subsets=[], eval__max_episodes=3)
    out = str(tmp_path / "seed0" / "eval_habitat" / "sft")
    res = {}
    repro._evaluate_once(cfg, res, "sft", "m", 0, False, out, kv)
    assert seen == [("eb_habitat", "hab", 3, out, "m")] and res["sft"][0]["base"]["episodes"] == 3
    cfg.repro.reuse = True
    again = {}
    repro._evaluate_once(cfg, again, "sft", "m", 0, False, out, kv)
    assert len(seen) == 1 and again == res
    repro._evaluate_once(cfg, again, "sft", "m", 1, True, str(tmp_path / "seed1" / "eval_habitat" / "sft"), kv)
    assert len(seen) == 1 and again["sft"][1] is again["sft"][0]


def test_extra_trajectories_spread_over_the_task_types(tmp_path):
    """The shipped subset is ordered by task type: the first 6 of the alternate half were all look_at_obj_in_light,
    so SFT->RFT learned one task; spread evenly, the extra part holds several types."""
    import launch.repro as repro

    src = os.path.join(os.path.dirname(__file__), "..", "..", "data", "alfred", "alfred_subset_train.jsonl")
    paths = repro._split_source(src, str(tmp_path), 140, 6)
    types = [json.loads(x)["task_type"] for x in open(paths["extra"])]
    sft = {json.loads(x)["task_id"] for x in open(paths["sft"])}
    assert len(types) == 6 and len(set(types)) >= 5, types
    assert not sft & {json.loads(x)["task_id"] for x in open(paths["extra"])}


def test_sft_trajectories_spread_over_the_task_types(tmp_path):
    """repro.sft_spread: 100 SFT trajectories of the 140 alternate rows hold every task type; their first 100 miss
    the last two (repro_smol's SFT saw no pick_heat or pick_two task before), and neither part shares a trajectory."""
    import launch.repro as repro

    src = os.path.join(os.path.dirname(__file__), "..", "..", "data", "alfred", "alfred_subset_train.jsonl")
    every = {json.loads(x)["task_type"] for x in open(src)}
    for spread, want in ((False, 5), (True, len(every))):
        paths = repro._split_source(src, str(tmp_path / str(spread)), 100, 16, True, spread)
        sft = [json.loads(x) for x in open(paths["sft"])]
        assert len(sft) == 100 and len({r["task_type"] for r in sft}) == want == (7 if spread else 5)
        assert not {r["task_id"] for r in sft} & {json.loads(x)["task_id"] for x in open(paths["extra"])}


def test_more_sft_trajectories_join_sft_and_never_the_extra_ones(tmp_path):
    """repro.sft_more_src: every row of the file joins the SFT trajectories; one that is an extra trajectory, or a row
    without a task_id, stops the repro naming the key, the file and the row."""
    import launch.repro as repro
    from embrl.config import ConfigError
    from launch.repro_config import check_inputs, load_repro_config

    alfred = os.path.join(os.path.dirname(__file__), "..", "..", "data", "alfred")
    more = os.path.join(alfred, "alfred_subset_train_more.jsonl")
    cfg = load_repro_config(CONFIG, ["repro.sft_trajectories=100", "repro.extra_trajectories=16", "repro.sft_spread=true",
                               f"repro.sft_more_src={more}"])
    paths = repro.training_sources(cfg, str(tmp_path / "ok"))
    sft = [json.loads(x)["task_id"] for x in open(paths["sft"])]
    extra = {json.loads(x)["task_id"] for x in open(paths["extra"])}
    assert len(sft) == len(set(sft)) == 200 and sft[100:] == [json.loads(x)["task_id"] for x in open(more)]
    assert len(extra) == 16 and not set(sft) & extra
    bad = tmp_path / "bad.jsonl"
    bad.write_text(open(more).readline() + open(paths["extra"]).readlines()[3])
    with pytest.raises(ConfigError, match=r"'repro.sft_more_src' \(.*bad.jsonl\) row 2: .* is one of the extra trajectories'"):
        repro.training_sources(load_repro_config(CONFIG, ["repro.extra_trajectories=16", f"repro.sft_more_src={bad}"]), str(tmp_path / "b"))
    other_trial = dict(json.loads(open(paths["extra"]).readlines()[5]), task_id="trial_T0", trial="trial_T0")  # its task folder
    bad.write_text(open(more).readline() + json.dumps(other_trial) + "\n")
    with pytest.raises(ConfigError, match=r"row 2: .*-\d+ is one of the extra trajectories'"):
        repro.training_sources(load_repro_config(CONFIG, ["repro.extra_trajectories=16", f"repro.sft_more_src={bad}"]), str(tmp_path / "d"))
    bad.write_text(open(more).readline() + '{"task": 1}\n')
    with pytest.raises(ConfigError, match=r"row 2: not a trajectory with a task_id"):
        repro.training_sources(load_repro_config(CONFIG, [f"repro.sft_more_src={bad}"]), str(tmp_path / "c"))
    with pytest.raises(ConfigError, match=r"'repro.sft_more_src' does not exist: .*nope.jsonl"):
        check_inputs(load_repro_config(CONFIG, [f"repro.sft_more_src={tmp_path / 'nope.jsonl'}"]))


def test_the_shipped_more_trajectories_are_train_rows_the_subset_and_valid_seen_do_not_hold():
    """data/alfred/alfred_subset_train_more.jsonl (repro_smol's more SFT data): 100 trajectories of every task type,
    none in the shipped train subset, none of a task folder the evaluation's valid_seen holds (../shared's whole
    split when it is there)."""
    alfred = os.path.join(os.path.dirname(__file__), "..", "..", "data", "alfred")
    more = [json.loads(x) for x in open(os.path.join(alfred, "alfred_subset_train_more.jsonl"))]
    subset = {json.loads(x)["task_id"] for x in open(os.path.join(alfred, "alfred_subset_train.jsonl"))}
    seen = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "data", "alfred", "alfred_valid_seen.jsonl")
    if not os.path.exists(seen):
        seen = os.path.join(alfred, "alfred_subset_valid_seen.jsonl")
    seen_dirs = {json.loads(x)["task_dir"] for x in open(seen)}
    assert len(more) == len({r["task_id"] for r in more}) == 100 and len({r["task_type"] for r in more}) == 7
    assert not {r["task_id"] for r in more} & subset and not {r["task_dir"] for r in more} & seen_dirs


def test_the_repro_trains_on_the_protocol_it_evaluates(tmp_path):
    import launch.repro as repro
    from embrl.config import ConfigError
    from launch.repro_config import load_repro_config
    from tests.unit.test_eval import write_prompt_files

    folder = write_prompt_files(tmp_path / "eb")
    splits = os.path.join(folder, "eb_alfred_splits.json")
    cfg = repro._training_protocol(load_repro_config(CONFIG, [f"repro.eval_splits={splits}"]))
    assert cfg.data.protocol == cfg.eval.protocol == "embodiedbench" and cfg.data.prompt_dir == folder
    assert cfg.data.n_shot == cfg.eval.n_shot == 0
    for over, match in ((["data.protocol=embrl_v0"], "'data.protocol' \\(embrl_v0\\) and 'eval.protocol' \\(embodiedbench\\) differ"),
                        (["data.n_shot=2"], "'data.n_shot' \\(2\\) and 'eval.n_shot' \\(0\\) differ"),
                        (["repro.rft_action_space=rft225"], "'repro.rft_action_space'=eb_alfred")):
        with pytest.raises(ConfigError, match=match):
            repro._training_protocol(load_repro_config(CONFIG, [f"repro.eval_splits={splits}", *over]))
    v0 = load_repro_config(CONFIG, ["eval.protocol=embrl_v0", "data.protocol=embrl_v0"])
    assert repro._training_protocol(v0).data.prompt_dir is None


@pytest.mark.parametrize("preset", ["repro_mini", "repro_mini_linear", "repro_mini_no_filter", "repro_mini_online", "repro_fast", "repro_smol",
                                    "repro_smol_fast", "repro_smol_linear", "repro_smol_no_filter"])
def test_every_repro_preset_trains_on_the_protocol_it_evaluates(preset, tmp_path):
    """A preset whose data and eval protocols disagree stops `embrl repro` before anything trains."""
    import launch.repro as repro
    from launch.repro_config import load_repro_config
    from tests.unit.test_eval import write_prompt_files

    splits = os.path.join(write_prompt_files(tmp_path / "eb"), "eb_alfred_splits.json")
    cfg = load_repro_config(os.path.join(os.path.dirname(CONFIG), f"{preset}.yaml"), [f"repro.eval_splits={splits}"])
    assert repro._training_protocol(cfg).data.protocol == cfg.eval.protocol


def test_reuse_keeps_an_rft_that_ended_when_its_data_ran_out(tmp_path):
    """A strict filter draws prompts faster than it trains them, so an RFT can finish before rft.max_steps when the
    feeder has served rft.num_episodes passes (repro_mini under EmbodiedBench's protocol: step 20 of 30). That run is
    finished: repro.reuse keeps it instead of training it again; a run stopped early with data left is not."""
    from embrl import checkpoint as ckpt
    from launch.repro import _finished_rft

    root = str(tmp_path / "checkpoints")

    def save(step, episode):
        tmp = ckpt.tmp_dir(root, step)
        with open(os.path.join(tmp, "driver_state.json"), "w") as f:
            json.dump({"step": step, "feeder": {"episode": episode, "pos": 0}}, f)
        return ckpt.finalize(tmp, root, step, {"step": step})

    assert _finished_rft(root, 30, 40) is None  # nothing saved
    save(10, 12)
    assert _finished_rft(root, 30, 40) is None  # stopped (SIGTERM, a crash) with data left
    last = save(20, 40)
    assert _finished_rft(root, 30, 40) == last  # the data ran out: finished
    assert _finished_rft(root, 30, 41) is None
    at_max = save(30, 35)
    assert _finished_rft(root, 30, 40) == at_max


def test_online_stage_reuse_and_budget_follow_the_generated_tokens(tmp_path):
    """SFT->RFT online's budget is what the offline checkpoint counted; a checkpoint from before the count is refused
    by name; an online run whose generation reached the budget is finished (kept by repro.reuse), one below it is not.
    The stage's config is the offline one with reward.mode=online on the same trajectories, then the overrides."""
    from embrl import checkpoint as ckpt
    from embrl.config import ConfigError
    from launch.repro import _finished_rft, _generated_tokens, _online_cfg
    from launch.repro_config import load_repro_config

    root = str(tmp_path / "checkpoints")

    def save(step, counters):
        tmp = ckpt.tmp_dir(root, step)
        with open(os.path.join(tmp, "driver_state.json"), "w") as f:
            json.dump({"step": step, "feeder": {"episode": 1, "pos": 0}, "counters": counters}, f)
        return ckpt.finalize(tmp, root, step, {"step": step})

    old = save(3, {"samples_generated": 64})
    with pytest.raises(ConfigError, match="predates the generated-token count.*delete that seed's rft/"):
        _generated_tokens(old)
    below = save(4, {"tokens_generated": 9_999})
    assert _generated_tokens(below) == 9_999 and _finished_rft(root, 30, 40, 10_000) is None
    spent = save(5, {"tokens_generated": 10_250})
    assert _finished_rft(root, 30, 40, 10_000) == spent and _finished_rft(root, 30, 40) is None
    cfg = load_repro_config(os.path.join(os.path.dirname(CONFIG), "repro_mini_online.yaml"), ["eval.protocol=embrl_v0", "data.protocol=embrl_v0"])
    o = _online_cfg(cfg, cfg, "data/alfred/alfred_subset_train.jsonl", str(tmp_path / "seed0"), 10_000)
    assert (o.reward.mode, o.online.src, o.online.protocol, o.rft.max_generated_tokens) == ("online", "data/alfred/alfred_subset_train.jsonl", "embrl_v0", 10_000)
    assert (o.reward.progress_weight, o.reward.turn_format_weight, o.filter.enabled, o.data.overlong) == (1.0, 1.0, False, "truncate")
    assert o.logging.output_dir == str(tmp_path / "seed0" / "rft_online") and cfg.reward.mode == "offline"
    online = os.path.join(os.path.dirname(CONFIG), "repro_mini_online.yaml")
    for bad, match in ((["repro.online_overrides=[reward.nope=1]"], "unknown config key 'reward.nope' \\(repro.online_overrides\\)"),
                       (["repro.online_overrides=[reward.progress_weight=3]"], "'reward.progress_weight' is 3.0"),
                       (["repro.online_overrides=[reward.mode=offline]"], "may not set 'reward.mode'"),
                       (["repro.online_overrides=[checkpoint.save_dir=/x]"], "may not set 'checkpoint.save_dir'"),
                       (["repro.models=[sft,sft_rft]"], "'repro.online_overrides' applies to the sft_rft_online stage"),
                       (["repro.rft_action_space=rft225"], "'repro.rft_action_space'=eb_alfred"),
                       (["repro.models=[sft,sft_rft_onlin]"], "'repro.models' must be a non-empty list of .*sft_rft_online")):
        with pytest.raises(ConfigError, match=match):
            c = load_repro_config(online, bad)
            _online_cfg(c, c, c.data.src, str(tmp_path), None)
    # from the command line: exit 2 before anything is written
    out = tmp_path / "never"
    p = subprocess.run([sys.executable, "-m", "launch.cli", "repro", "mini", "--config", online, f"repro.out_dir={out}",
                        "repro.online_overrides=[rft.max_generated_tokens=5]"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "may not set 'rft.max_generated_tokens'" in p.stderr and not out.exists()


def test_a_kept_offline_checkpoint_without_the_token_count_stops_the_online_repro_before_training(tmp_path):
    """repro.reuse on a repro-mini directory from before the count: refused up front, naming the checkpoint."""
    from embrl import checkpoint as ckpt
    from embrl.config import ConfigError
    from launch.repro import _check_online_stage
    from launch.repro_config import load_repro_config

    root = tmp_path / "repro"
    tmp = ckpt.tmp_dir(str(root / "seed1" / "rft" / "checkpoints"), 30)
    with open(os.path.join(tmp, "driver_state.json"), "w") as f:
        json.dump({"step": 30, "feeder": {"episode": 3}, "counters": {"samples_generated": 10}}, f)
    ckpt.finalize(tmp, str(root / "seed1" / "rft" / "checkpoints"), 30, {"step": 30})
    cfg = load_repro_config(os.path.join(os.path.dirname(CONFIG), "repro_mini_online.yaml"),
                      ["eval.protocol=embrl_v0", "data.protocol=embrl_v0", f"repro.out_dir={root}", "repro.reuse=true"])
    with pytest.raises(ConfigError, match="seed1/rft/checkpoints/step_000030: this RFT checkpoint predates the generated-token count"):
        _check_online_stage(cfg, str(root))
    _check_online_stage(load_repro_config(os.path.join(os.path.dirname(CONFIG), "repro_mini_online.yaml"),
                                    ["eval.protocol=embrl_v0", "data.protocol=embrl_v0", f"repro.out_dir={root}"]), str(root))  # no reuse: retrained


def test_a_sigterm_in_the_rft_stage_stops_the_repro(monkeypatch):
    """SIGTERM makes an RFT run stop at a checkpoint and return; the repro must not then evaluate that half-trained
    model as its SFT->RFT row."""
    import actors.driver
    from launch.repro import _train_rft
    from launch.repro_config import load_repro_config

    cfg = load_repro_config(None, ["rft.max_steps=30"])
    monkeypatch.setattr(actors.driver, "run_training", lambda c: {"stopped": True, "steps": 3, "checkpoint": "/x/step_000003"})
    with pytest.raises(SystemExit, match=r"stopped \(SIGTERM\) in seed 2's RFT at step 3 of 30; .*repro.reuse=true"):
        _train_rft(cfg, 2)
    monkeypatch.setattr(actors.driver, "run_training", lambda c: {"stopped": False, "steps": 30, "checkpoint": "/x/step_000030"})
    assert _train_rft(cfg, 2) == "/x/step_000030"


def test_reuse_evaluates_again_when_the_episodes_differ(tmp_path, monkeypatch):
    """A kept summary is read back only for the same episodes: another eval.episode_pick or max_episodes evaluates
    again; a summary from before these keys were recorded counts as the first max_episodes."""
    import embrl.evaluation.runner as runner
    import launch.repro as repro
    from launch.repro_config import load_repro_config

    cfg = load_repro_config(None, ["repro.reuse=true"])
    seen = []

    def fake_eval(ecfg):
        seen.append((ecfg.eval.max_episodes, ecfg.eval.episode_pick))
        return {"summary": {"all": _summ(0.25, 0.5, episodes=ecfg.eval.max_episodes)}}

    monkeypatch.setattr(runner, "evaluate", fake_eval)
    out = tmp_path / "seed0" / "eval" / "sft"
    out.mkdir(parents=True)
    (out / "summary.json").write_text(json.dumps({"summary": {"all": _summ(0.0, 0.0, episodes=2)}}))  # no selection keys
    res = {}
    repro._evaluate_once(cfg, res, "sft", "m", 0, True, str(out), dict(eval__max_episodes=2))
    assert seen == [] and res["sft"][0]["all"]["success_rate"] == 0.0
    repro._evaluate_once(cfg, res, "sft", "m", 0, True, str(out), dict(eval__max_episodes=2, eval__episode_pick="spread"))
    assert seen == [(2, "spread")] and res["sft"][0]["all"]["success_rate"] == 0.25
    (out / "summary.json").write_text(json.dumps({"summary": {"all": _summ(0.5, 0.5, episodes=5)}, "max_episodes": 5, "episode_pick": "spread"}))
    repro._evaluate_once(cfg, res, "sft", "m", 0, True, str(out), dict(eval__max_episodes=5, eval__episode_pick="spread"))
    assert len(seen) == 1 and res["sft"][0]["all"]["success_rate"] == 0.5
    repro._evaluate_once(cfg, res, "sft", "m", 0, True, str(out), dict(eval__max_episodes=4, eval__episode_pick="spread"))
    assert seen[-1] == (4, "spread")
