"""`embrl repro mini`: the paper's comparison in miniature, on CPU. Per seed: a small model from scratch (base),
SFT on expert-rendered EB-ALFRED rows (SFT), more SFT on extra data (SFT->SFT), GRPO with the accuracy filter on
the same extra data as per-step RFT samples (SFT->RFT); each evaluated interactively in the symbolic EB-ALFRED (in-domain, seen) and, with repro.habitat_src, in
the generated EB-Habitat sets (out-of-domain, unseen: no EB-Habitat data enters SFT or RFT)."""

from __future__ import annotations

import copy
import json
import os
import statistics
import time
from typing import Any, Dict, Optional, Tuple

from embrl.config import ConfigError
from embrl.evaluation.stats import bootstrap_mean_ci, detectable_difference, fmt_ci, paired, wilson
from embrl.filenames import under
from embrl.memory import trim_heap
from embrl.safe_io import warn
from launch.inputs import check_inputs
from launch.repro_config import ReproRunConfig

DOMAINS = {"eb_alfred": "EB-ALFRED = in-domain (seen)", "eb_habitat": "EB-Habitat = out-of-domain (unseen)"}
# the paired comparisons the repro reports, (A, B): each stage against the model it starts from, and the RFT models
# against SFT->SFT, which trains on the same extra data by SFT (the paper's question); only models both run count
COMPARISONS = (("sft", "base"), ("sft_sft", "sft"), ("sft_rft", "sft"), ("sft_rft", "sft_sft"),
               ("sft_rft_online", "sft_rft"), ("sft_rft_online", "sft_sft"))
Outcomes = Dict[str, Dict[str, Tuple[float, float]]]  # subset -> episode id -> (task_success, task_progress)


def _evenly(rows: list, n: int) -> list:
    return [rows[i * len(rows) // n] for i in range(min(n, len(rows)))]


def _split_source(src: str, out_dir: str, n_sft: int, n_extra: int, spread: bool = True, sft_spread: bool = False) -> Dict[str, str]:
    """Alternate rows, so both halves hold every task type (the shipped subset is ordered by type); `spread` takes
    the extra rows evenly over their half (its first rows are all one task type), `sft_spread` the SFT rows over theirs."""
    with open(src) as f:
        rows = [line for line in f if line.strip()]
    half, rest = rows[0::2], rows[1::2]
    sft = _evenly(half, n_sft) if sft_spread else half[:n_sft]
    extra = _evenly(rest, n_extra) if spread else rest[:n_extra]
    os.makedirs(out_dir, exist_ok=True)
    paths = {"sft": os.path.join(out_dir, "sft_trajectories.jsonl"), "extra": os.path.join(out_dir, "extra_trajectories.jsonl")}
    for key, part in (("sft", sft), ("extra", extra)):
        with open(paths[key], "w") as f:
            f.writelines(part)
    return paths


def _add_sft_more(srcs: Dict[str, str], more_src: str) -> None:
    """Every row of `more_src` joins the SFT trajectories; an extra trajectory among them would let SFT see the data that
    SFT->SFT and SFT->RFT are compared on."""
    with open(more_src) as f:
        more = [line for line in f if line.strip()]
    with open(srcs["extra"]) as f:
        extra = [json.loads(line) for line in f if line.strip()]
    # another trial of an extra trajectory's task folder is the same task in the same scene
    taken = {r.get("task_id") for r in extra} | {r.get("task_dir") for r in extra}
    taken.discard(None)
    for i, line in enumerate(more, 1):
        try:
            row = json.loads(line)
            task = row["task_id"]
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"'repro.sft_more_src' ({more_src}) row {i}: not a trajectory with a task_id ({e})") from e
        hit = next((k for k in (task, row.get("task_dir")) if k in taken), None)
        if hit:
            raise ConfigError(f"'repro.sft_more_src' ({more_src}) row {i}: {hit} is one of the extra trajectories' "
                              "(SFT->SFT and SFT->RFT train on them; SFT must not)")
    with open(srcs["sft"], "a") as f:
        f.writelines(more)


def training_sources(cfg: ReproRunConfig, data: str) -> Dict[str, str]:
    """The SFT and the extra trajectories' files under `data`, as the repro trains on them."""
    R = cfg.repro
    srcs = _split_source(cfg.data.src, data, R.sft_trajectories, R.extra_trajectories, R.extra_spread, R.sft_spread)
    if R.extra_src:
        srcs["extra"] = _take(R.extra_src, os.path.join(data, "extra_trajectories.jsonl"), R.extra_trajectories)
    if R.sft_more_src:
        _add_sft_more(srcs, R.sft_more_src)
    return srcs


def _no_habitat_in_training(paths: Dict[str, str], habitat_src) -> None:
    """The paths SFT and RFT read; EB-Habitat must stay unseen for the comparison to be out-of-domain."""
    for what, path in paths.items():
        if habitat_src and path and under(path, habitat_src):
            raise ConfigError(f"the repro's {what} ({path}) is under 'repro.habitat_src' ({habitat_src}): no EB-Habitat data "
                              "may enter SFT or RFT")


def _training_protocol(cfg: ReproRunConfig) -> ReproRunConfig:
    """Every model is evaluated under the protocol it trained on: EmbodiedBench's ids and numbering and, with its
    prompt files (the evaluation's), its prompt in the SFT rows and RFT prompts."""
    d, e, R = cfg.data, cfg.eval, cfg.repro
    if d.protocol != e.protocol:
        raise ConfigError(f"'data.protocol' ({d.protocol}) and 'eval.protocol' ({e.protocol}) differ: the repro's models would be "
                          "evaluated on other action ids and prompts than they trained on")
    if e.protocol != "embodiedbench":
        return cfg
    if d.n_shot != e.n_shot:
        raise ConfigError(f"'data.n_shot' ({d.n_shot}) and 'eval.n_shot' ({e.n_shot}) differ: the evaluation prompt would not be "
                          "the one the models trained on")
    if R.rft_action_space != "eb_alfred":
        raise ConfigError("'eval.protocol'=embodiedbench trains RFT on the evaluation's per-scene ids: it needs "
                          f"'repro.rft_action_space'=eb_alfred (got {R.rft_action_space})")
    folder = d.prompt_dir or e.prompt_dir or os.path.dirname(os.path.abspath(R.eval_splits))
    return _with(cfg, data__prompt_dir=folder)


def _with(cfg: ReproRunConfig, **kv) -> ReproRunConfig:
    c = copy.deepcopy(cfg)
    for dotted, value in kv.items():
        obj = c
        parts = dotted.split("__")
        for p in parts[:-1]:
            obj = getattr(obj, p)
        setattr(obj, parts[-1], value)
    return c


def _finished_rft(root: str, max_steps: int, num_episodes: int, token_budget=None):
    """The checkpoint of an RFT run that finished: at rft.max_steps, or earlier where its data ran out (a strict filter
    draws prompts faster than it trains them: the run ends when the feeder has served rft.num_episodes passes) or
    where its generation reached `token_budget` (rft.max_generated_tokens)."""
    from embrl.checkpoint import list_complete

    done = list_complete(root)
    exact = [path for step, path in done if step == max_steps]
    if exact:
        return exact[-1]
    if not done:
        return None
    path = done[-1][1]
    try:
        with open(os.path.join(path, "driver_state.json")) as f:
            st = json.load(f)
    except (OSError, ValueError):
        return None
    spent = token_budget is not None and st.get("counters", {}).get("tokens_generated", 0) >= token_budget
    return path if spent or st.get("feeder", {}).get("episode", 0) >= num_episodes else None


def _generated_tokens(ckpt_path: str) -> int:
    """The tokens an RFT run generated up to this checkpoint (every sample, kept or filtered out)."""
    with open(os.path.join(ckpt_path, "driver_state.json")) as f:
        st = json.load(f)
    if "tokens_generated" not in st["counters"]:
        raise ConfigError(f"{ckpt_path}: this RFT checkpoint predates the generated-token count, so SFT->RFT online cannot be "
                          "given the same budget: delete that seed's rft/ directory and rerun with repro.reuse=true")
    # generated and scored before the checkpoint, counted when a next step takes them (experimental.stream, async_rollout)
    later = list(st.get("stream_carry") or []) + list((st.get("prefetched") or {}).get("results") or [])
    return int(st["counters"]["tokens_generated"]) + sum(int(r.get("generated_tokens", 0)) for r in later)


def _rft_cfg(cfg: ReproRunConfig, sft: str, extra_src: str, data: str, sd: str, seed: int) -> ReproRunConfig:
    space = cfg.repro.rft_action_space
    return _with(cfg, model__path=sft, model__build_tiny_if_missing=False, data__src=extra_src,
                 data__dataset_dir=os.path.join(data, f"rft_{space}"), data__action_space=space,
                 data__prompt_template="rft" if space == "rft225" else "eb_alfred", logging__output_dir=os.path.join(sd, "rft"),
                 rft__seed=seed, rollout__seed=1234 + seed, learner__seed=seed, checkpoint__save_dir=os.path.join(sd, "rft", "checkpoints"))


def _check_online_stage(cfg: ReproRunConfig, root: str) -> None:
    """Before anything trains: the online stage's config as each seed will build it, and (repro.reuse) that every kept
    offline SFT->RFT checkpoint counted its generated tokens, the online budget."""
    for seed in cfg.repro.seeds:
        sd = os.path.join(root, f"seed{seed}")
        check_inputs(_online_cfg(_rft_cfg(cfg, cfg.model.path, cfg.data.src, os.path.join(root, "data"), sd, seed), cfg, cfg.data.src, sd, None),
                     "train")
        done = _finished_rft(os.path.join(sd, "rft", "checkpoints"), cfg.rft.max_steps, cfg.rft.num_episodes) if cfg.repro.reuse else None
        if done and "sft_rft" in cfg.repro.models:
            _generated_tokens(done)


def _online_cfg(rft_cfg: ReproRunConfig, cfg: ReproRunConfig, extra_src: str, sd: str, budget) -> ReproRunConfig:
    """SFT->RFT online: the offline stage's settings, the same trajectories as whole episodes, its own output."""
    from embrl.config import with_overrides

    c = _with(rft_cfg, reward__mode="online", online__src=extra_src, online__protocol=cfg.data.protocol,
              logging__output_dir=os.path.join(sd, "rft_online"), checkpoint__save_dir=os.path.join(sd, "rft_online", "checkpoints"),
              rft__max_generated_tokens=budget)
    return with_overrides(c, cfg.repro.online_overrides, "repro.online_overrides")


def _train_rft(rft_cfg: ReproRunConfig, seed: int) -> str:
    from actors.driver import run_training

    res = run_training(rft_cfg)
    if res["stopped"]:
        # SIGTERM ends the RFT stage at a checkpoint; evaluating that half-trained model as SFT->RFT would put a wrong
        # row in the table, so the repro stops too
        raise SystemExit(f"repro: stopped (SIGTERM) in seed {seed}'s RFT at step {res['steps']} of {rft_cfg.rft.max_steps}; "
                         "what finished is kept: rerun with repro.reuse=true to go on (this RFT trains again)")
    return res["checkpoint"]


def _rft_stage(rcfg: ReproRunConfig, seed: int, done, starved: Dict[int, Any], what: str, label: str, logs: list, labels: list):
    """An RFT stage's model (a kept checkpoint's, or trained now), or None when its filter starved: one seed's policy
    giving the filter nothing is a result of the comparison, not a reason to lose the others. Its log joins the
    curves when it trained at least one step."""
    from actors.driver import FilterStarvation

    path = None
    try:
        path = os.path.join(done or _train_rft(rcfg, seed), "model")
    except FilterStarvation as e:
        starved[seed] = {"step": e.step, "error": str(e), "generated_tokens": e.generated_tokens}
        print(f"repro: seed {seed}: {what} starved at step {e.step}, so this seed has no {what} model: {e}", flush=True)
    if path is not None or starved[seed]["step"] > 1:
        logs.append(rcfg.logging.output_dir)
        labels.append(label + (" (starved)" if path is None else ""))
    return path


def _saved_model(path: str) -> bool:
    return os.path.isfile(os.path.join(path, "config.json"))


def _count_rows(path: str) -> int:
    with open(path) as f:
        return sum(1 for line in f if line.strip())


def _take(src: str, dst: str, n: int) -> str:
    with open(src) as f:
        rows = [line for line in f if line.strip()][:n]
    with open(dst, "w") as f:
        f.writelines(rows)
    return dst


def _build_base(cfg: ReproRunConfig, out: str, seed: int) -> str:
    from embrl.models.tiny import build_tiny_model

    size = copy.deepcopy(cfg.model.tiny)
    size.seed = seed
    return build_tiny_model(cfg.model.kind, out, size, corpus_src=cfg.data.src, replace=True)  # the run's own base: rebuilt each run


def pretrained_base(cfg: ReproRunConfig):
    """The pretrained model SFT starts from (repro.base_model, or model.path with repro.base_from=model), or None
    when each seed builds a small model from random weights."""
    R = cfg.repro
    path = R.base_model or (cfg.model.path if R.base_from == "model" else None)
    if path is not None and not _saved_model(path):
        raise ConfigError(f"the repro's base model {path} ('repro.base_from=model' takes 'model.path') is not an HF model directory; "
                          "for SmolLM2: embrl model import-gguf --out " + path)
    return path


def _check_generation_room(cfg: ReproRunConfig, tokenizer_dir: str, data: str) -> None:
    """The generation limits against the expert's answers in the model's tokenizer (embrl/data/target_room.py)."""
    from transformers import AutoTokenizer

    from embrl.data.sft_rows import read_sharegpt
    from embrl.data.target_room import assistant_lengths, check_room

    if cfg.repro.max_cut_answers >= 1:
        return
    tok = AutoTokenizer.from_pretrained(tokenizer_dir)
    rows = []
    for sub in ("sft_rows", "extra_rows"):
        if os.path.isfile(os.path.join(data, sub, "sft.jsonl")):
            rows += read_sharegpt(os.path.join(data, sub))[0]
    limits = {"eval.max_new_tokens": cfg.eval.max_new_tokens}
    if {"sft_rft", "sft_rft_online"} & set(cfg.repro.models):
        limits["rollout.generate_max_len"] = cfg.rollout.generate_max_len
    for w in check_room(assistant_lengths(rows, tok), limits, f"{data}/{{sft_rows,extra_rows}} ({tokenizer_dir}'s tokenizer)",
                        cfg.repro.max_cut_answers):
        warn(w.removeprefix("warning: "))


def _base_and_sft(cfg: ReproRunConfig, R: Any, data: str, sd: str, seed: int):
    from embrl.sft import run_sft

    pretrained = pretrained_base(cfg)
    base, sft = pretrained or os.path.join(sd, "base"), os.path.join(sd, "sft", "model")
    if R.reuse and _saved_model(base) and _saved_model(sft):
        return base, sft  # the per-seed SFT of an earlier run into the same out_dir
    if pretrained is None:
        base = _build_base(cfg, base, seed)
    start = base
    if R.warmup_epochs > 0:
        start = run_sft(_with(cfg, model__path=base, sft__dataset=os.path.join(data, "sft_rows"), sft__output_dir=os.path.join(sd, "sft_warmup"),
                              sft__seed=seed, sft__user_from=R.warmup_user_from, sft__num_train_epochs=R.warmup_epochs,
                              sft__learning_rate=R.warmup_learning_rate, sft__group_by_prompt=False), progress=False)["model"]
    sft = run_sft(_with(cfg, model__path=start, sft__dataset=os.path.join(data, "sft_rows"), sft__output_dir=os.path.join(sd, "sft"),
                        sft__seed=seed), progress=False)["model"]
    return base, sft


def run_repro(cfg: ReproRunConfig) -> Dict[str, Any]:
    from embrl.data.sft_expert import build_sft_expert
    from embrl.plot import plot
    from embrl.sft import run_sft

    R = cfg.repro
    check_inputs(cfg, "repro")  # the files its keys and stages name, before anything trains
    if cfg.eval.protocol == "embodiedbench":  # its prompt files are checked before anything trains
        from embrl.evaluation.runner import prompt_files

        prompt_files(_with(cfg, eval__splits=R.eval_splits))
    cfg = _training_protocol(cfg)
    n_habitat = R.habitat_episodes_per_subset or R.eval_episodes_per_subset
    if R.habitat_src:  # its episodes are generated before anything trains
        from embrl.evaluation.tasks import load_habitat_tasks

        load_habitat_tasks(R.habitat_src, [], n_habitat, cfg.eval.habitat_seed)
    pretrained_base(cfg)  # before anything trains
    if "sft_rft_online" in R.models:  # the online stage's config (its overrides, online keys) too
        _check_online_stage(cfg, R.out_dir)
    if not R.reuse:  # a fresh run into an old out_dir must not pick up that run's SFT checkpoints (other data maybe)
        cfg = _with(cfg, sft__resume=None)
    root = R.out_dir
    t0 = time.time()
    data = os.path.join(root, "data")
    srcs = training_sources(cfg, data)
    _no_habitat_in_training({"data.src": cfg.data.src, "SFT trajectories": srcs["sft"], "extra trajectories": srcs["extra"],
                             "SFT/RFT data directory": data, "more SFT trajectories": R.sft_more_src}, R.habitat_src)
    if R.sft_model is None:
        build_sft_expert(srcs["sft"], os.path.join(data, "sft_rows"), cfg, progress=False)
    build_sft_expert(srcs["extra"], os.path.join(data, "extra_rows"), cfg, progress=False)
    known_tokenizer = R.sft_model or pretrained_base(cfg)  # there before anything trains
    if known_tokenizer:
        _check_generation_room(cfg, known_tokenizer, data)
    room_checked = bool(known_tokenizer)
    results: Dict[str, Dict[int, Any]] = {}
    habitat: Dict[str, Dict[int, Any]] = {}
    evals = [("eval", results, dict(eval__domain="eb_alfred", eval__src=R.eval_src, eval__splits=R.eval_splits, eval__max_episodes=R.eval_episodes_per_subset))]
    if R.habitat_src:  # the same policy settings; the six generated sets, the same episodes for every seed and model
        evals.append(("eval_habitat", habitat, dict(eval__domain="eb_habitat", eval__habitat_src=R.habitat_src, eval__subsets=[],
                                                   eval__max_episodes=n_habitat)))
    timings: Dict[str, float] = {}
    rft_logs, rft_labels, starved = [], [], {}
    online: Dict[int, Dict[str, Any]] = {}  # SFT->RFT online per seed: its token budget and what it generated
    starved_online: Dict[int, Dict[str, Any]] = {}
    shared = None
    one_sft = R.shared_sft or R.sft_model is not None  # one base + SFT model for every seed

    episodes: Dict[str, Dict[str, Dict[int, Outcomes]]] = {sub: {} for sub, _, _ in evals}  # per model and seed

    def evaluate_models(seed: int, sd: str, models) -> None:
        for name, path in models:
            if path is None or name not in R.models:
                continue
            for sub, res, kv in evals:
                t = time.time()
                _evaluate_once(cfg, res, name, path, seed, one_sft, os.path.join(sd, sub, name), kv)
                _keep_outcomes(episodes[sub], res, name, seed, R.seeds[0], os.path.join(sd, sub, name))
                timings[sub] = timings.get(sub, 0) + time.time() - t

    for seed in R.seeds:
        sd = os.path.join(root, f"seed{seed}")
        t = time.time()
        if shared is None and R.sft_model is not None:
            shared = (pretrained_base(cfg) or _build_base(cfg, os.path.join(sd, "base"), seed), R.sft_model)
        elif shared is None or not one_sft:
            shared = _base_and_sft(cfg, R, data, sd, seed)
            timings["sft"] = timings.get("sft", 0) + time.time() - t
        base, sft = shared
        if not room_checked:  # a model from scratch has its tokenizer once the first SFT is built
            _check_generation_room(cfg, sft, data)
            room_checked = True
        # base's and SFT's rows first: they are in the table before the seed's SFT->SFT and RFT run (hours on CPU)
        evaluate_models(seed, sd, (("base", base), ("sft", sft)))
        t = time.time()
        sft_sft = os.path.join(sd, "sft_sft", "model")
        if "sft_sft" not in R.models:
            sft_sft = None
        elif not (R.reuse and _saved_model(sft_sft)):
            sft_sft = run_sft(_with(cfg, model__path=sft, sft__dataset=os.path.join(data, "extra_rows"), sft__output_dir=os.path.join(sd, "sft_sft"),
                                    sft__seed=seed, sft__warmup_ratio=0.0), progress=False)["model"]
        timings["sft_sft"] = timings.get("sft_sft", 0) + time.time() - t
        t = time.time()
        rft_cfg = _rft_cfg(cfg, sft, srcs["extra"], data, sd, seed)
        done = _finished_rft(os.path.join(sd, "rft", "checkpoints"), cfg.rft.max_steps, cfg.rft.num_episodes) if R.reuse else None
        rft = None
        if "sft_rft" in R.models:
            rft = _rft_stage(rft_cfg, seed, done, starved, "SFT->RFT", f"seed {seed}", rft_logs, rft_labels)
        timings["rft"] = timings.get("rft", 0) + time.time() - t
        t = time.time()
        rft_online = None
        if "sft_rft_online" in R.models:
            # the same generation cost as this seed's offline SFT->RFT (a starved one spent its tokens too)
            if rft is not None:
                budget = _generated_tokens(os.path.dirname(rft))
            else:
                budget = starved[seed]["generated_tokens"] if seed in starved else None
            ocfg = _online_cfg(rft_cfg, cfg, srcs["extra"], sd, budget)
            done = _finished_rft(ocfg.checkpoint.save_dir, ocfg.rft.max_steps, ocfg.rft.num_episodes, budget) if R.reuse else None
            rft_online = _rft_stage(ocfg, seed, done, starved_online, "SFT->RFT online", f"seed {seed} online", rft_logs, rft_labels)
            if rft_online is not None:
                online[seed] = {"token_budget": budget, "generated_tokens": _generated_tokens(os.path.dirname(rft_online))}
        timings["rft_online"] = timings.get("rft_online", 0) + time.time() - t
        evaluate_models(seed, sd, (("sft_sft", sft_sft), ("sft_rft", rft), ("sft_rft_online", rft_online)))
    table = aggregate(results, episodes["eval"])
    out = {"models": table, "paired": compare(episodes["eval"]), "seeds": list(R.seeds), "per_seed": results, "timings_s": timings, "wall_s": time.time() - t0,
           "rft_action_space": R.rft_action_space, "eval_src": R.eval_src, "eval_splits": R.eval_splits,
           "shared_sft": one_sft, "warmup_epochs": R.warmup_epochs,
           "sft_model": R.sft_model, "base_model": R.base_model, "extra_src": R.extra_src, "sft_more_src": R.sft_more_src,
           "sft_trajectories": None if R.sft_model else _count_rows(srcs["sft"]), "extra_trajectories": _count_rows(srcs["extra"]),
           "starved": starved}
    if "sft_rft_online" in R.models:
        out["online"] = {"per_seed": online, "starved": starved_online, "overrides": list(R.online_overrides)}
    if R.habitat_src:
        out["domains"] = dict(DOMAINS)
        out["habitat"] = {"models": aggregate(habitat, episodes["eval_habitat"]), "paired": compare(episodes["eval_habitat"]), "per_seed": habitat, "src": R.habitat_src, "episodes_per_subset": n_habitat,
                          "generator_seed": cfg.eval.habitat_seed}
    with open(os.path.join(root, "results.json"), "w") as f:
        json.dump(out, f, indent=2)
    with open(os.path.join(root, "results.md"), "w") as f:
        f.write(markdown(table, out) + "\n")
    if rft_logs:
        plot(rft_logs, os.path.join(root, "rft_curves.png"), labels=rft_labels)
    print(markdown(table, out))
    return out


def _evaluate_once(cfg: ReproRunConfig, res: Dict[str, Dict[int, Any]], name: str, path: str, seed: int, one_sft: bool, out: str,
                   kv: Dict[str, Any]) -> None:
    from embrl.evaluation.runner import evaluate

    R = cfg.repro
    # greedy decoding of one shared model on the same episodes gives the same records for every seed
    if name in ("base", "sft") and seed != R.seeds[0] and cfg.eval.temperature == 0 and one_sft:
        res[name][seed] = res[name][R.seeds[0]]
        return
    ecfg = _with(cfg, model__path=path, eval__policy="model", eval__out=out, eval__seed=seed, **kv)
    prior = os.path.join(out, "summary.json")
    if R.reuse and os.path.isfile(prior):
        with open(prior) as f:
            kept = json.load(f)
        # the same episodes only: a summary from before episode_pick was recorded took the first ones
        if (kept.get("max_episodes", ecfg.eval.max_episodes), kept.get("episode_pick", "first")) == (ecfg.eval.max_episodes, ecfg.eval.episode_pick):
            res.setdefault(name, {})[seed] = kept["summary"]
            return
        print(f"repro: {prior} evaluated other episodes (max_episodes={kept.get('max_episodes')}, "
              f"episode_pick={kept.get('episode_pick', 'first')}): evaluating {name} again")
    res.setdefault(name, {})[seed] = evaluate(ecfg)["summary"]
    trim_heap()  # the in-process engine's memory, before the next stage starts its actors


def episode_outcomes(folder: str) -> Outcomes:
    """Per subset, each episode's (success, progress) from the records an evaluation wrote under `folder`/episodes
    (runner._evaluate keeps only its own there), with the pooled "all" as the evaluation's summary has it. An
    episode's id is its subset, its position there and its task: the same for every model on the same episodes."""
    out: Outcomes = {}
    root = os.path.join(folder, "episodes")
    for sub in sorted(os.scandir(root), key=lambda e: e.name) if os.path.isdir(root) else []:
        for f in sorted(os.scandir(sub.path), key=lambda e: e.name) if sub.is_dir() else []:
            if not f.name.endswith(".json"):
                continue
            try:
                with open(f.path) as fh:
                    r = json.load(fh)
                key = f"{r['subset']}/{int(r['index']):03d}/{r['task']}"
                out.setdefault(r["subset"], {})[key] = (float(r["task_success"]), float(r["task_progress"]))
            except (OSError, ValueError, KeyError, TypeError):
                continue  # not a record: the table pairs fewer episodes and says so (only_a / only_b)
    if len(out) > 1:
        out["all"] = {k: v for sub in list(out.values()) for k, v in sub.items()}
    return out


def _keep_outcomes(store: Dict[str, Dict[int, Outcomes]], res: Dict[str, Dict[int, Any]], name: str, seed: int, first_seed: int,
                   folder: str) -> None:
    """One evaluation's episode outcomes, for the intervals and the paired comparisons. A later seed that reused the
    first seed's summary (a shared greedy model) adds nothing: its records are the first seed's, and counting
    them twice would make two copies of one episode look like two pieces of evidence."""
    if seed != first_seed and res[name][seed] is res[name].get(first_seed):
        return
    store.setdefault(name, {})[seed] = episode_outcomes(folder)


def _seed_means(by_seed: Dict[int, Outcomes], sub: str) -> Dict[str, Tuple[float, float]]:
    """Each episode's success and progress averaged over the seeds that evaluated it: the episode, not the
    (seed, episode) pair, is the unit of sampling, since every seed sees the same episodes."""
    acc: Dict[str, list] = {}
    for outcomes in by_seed.values():
        for key, v in outcomes.get(sub, {}).items():
            acc.setdefault(key, []).append(v)
    return {k: (statistics.fmean(s for s, _ in vs), statistics.fmean(p for _, p in vs)) for k, vs in acc.items()}


def _row_intervals(vals: list, n: int, per_episode: Dict[str, Tuple[float, float]]) -> Dict[str, Any]:
    """95% intervals over the episodes, for the seed-mean rates: how far they could move on another draw of as many
    episodes (the spread over seeds is the ± column). From the per-episode outcomes where the records were found;
    otherwise success from the counts (Wilson needs only the rate and n) and progress only where one seed's summary
    carries its own bootstrap interval, since a bootstrap needs the episodes."""
    if per_episode and len(per_episode) == n:
        succ = wilson(sum(s for s, _ in per_episode.values()), n)
        prog = bootstrap_mean_ci([p for _, p in per_episode.values()])
        source = "episodes"
    else:
        succ = wilson(statistics.fmean(v["success_rate"] for v in vals) * n, n)
        # one evaluation's own interval holds for it alone (later seeds of a shared greedy model are the same object)
        prog = vals[0].get("progress_ci") if len({id(v) for v in vals}) == 1 else None
        source = "counts"
    return {"success_ci": list(succ) if succ else None, "progress_ci": list(prog) if prog else None, "ci_from": source,
            "detectable_difference": detectable_difference(n)}


def aggregate(results: Dict[str, Dict[int, Any]], episodes: Optional[Dict[str, Dict[int, Outcomes]]] = None) -> Dict[str, Dict[str, Dict[str, float]]]:
    """Per model and subset: means and spreads over seeds, and 95% intervals over episodes (`episodes`: per model and
    seed, episode_outcomes; without it the intervals come from the counts)."""
    table: Dict[str, Dict[str, Dict[str, float]]] = {}
    for model, by_seed in results.items():
        subsets = sorted({s for summ in by_seed.values() for s in summ})
        for sub in subsets:
            vals = [summ[sub] for summ in by_seed.values() if sub in summ]
            row = {}
            for metric in ("success_rate", "progress_rate", "env_steps", "planner_output_errors", "invalid_action_ratio", "format_reward_mean"):
                xs = [v[metric] for v in vals if metric in v]
                if not xs:
                    continue
                row[metric] = statistics.fmean(xs)
                row[metric + "_std"] = statistics.pstdev(xs) if len(xs) > 1 else 0.0
            row["episodes"] = vals[0]["episodes"]
            row.update(_row_intervals(vals, row["episodes"], _seed_means((episodes or {}).get(model, {}), sub)))
            table.setdefault(model, {})[sub] = row
    return table


def compare(episodes: Dict[str, Dict[int, Outcomes]]) -> Dict[str, Dict[str, Any]]:
    """The paired comparisons (COMPARISONS) per subset, over the episodes both models were evaluated on, matched by
    episode id: success wins / losses / ties with the exact sign-test p (McNemar's on one seed's 0/1 outcomes; on
    seed means, the sign test of the per-episode mean), and the mean progress difference. Keyed "A vs B"."""
    out: Dict[str, Dict[str, Any]] = {}
    for a, b in COMPARISONS:
        if a not in episodes or b not in episodes:
            continue
        subs = {s for o in episodes[a].values() for s in o} & {s for o in episodes[b].values() for s in o}
        for sub in sorted(subs, key=lambda s: (s != "all", s)):
            ea, eb = _seed_means(episodes[a], sub), _seed_means(episodes[b], sub)
            row = paired({k: s for k, (s, _) in ea.items()}, {k: s for k, (s, _) in eb.items()})
            row["progress_difference"] = paired({k: p for k, (_, p) in ea.items()}, {k: p for k, (_, p) in eb.items()})["mean_difference"]
            row["detectable_difference"] = detectable_difference(row["n"])
            out.setdefault(f"{a} vs {b}", {})[sub] = row
    return out


def paired_lines(comparisons: Dict[str, Dict[str, Any]]) -> list:
    """The paired table: per comparison and subset, the episodes paired, wins / losses / ties on success, the
    sign-test p, the mean differences (A - B) and the difference as many episodes could detect."""
    if not comparisons:
        return ["paired comparisons: none (no two compared models with episode records under this out_dir)"]
    lines = ["| A vs B | subset | paired episodes | success wins / losses / ties | sign-test p | Δ success | Δ progress | detectable Δ |",
             "|---|---|---|---|---|---|---|---|"]
    for pair, subs in comparisons.items():
        for sub, r in subs.items():
            unpaired = f" (unpaired: {r['only_a']} / {r['only_b']})" if r["only_a"] or r["only_b"] else ""
            lines.append(f"| {pair} | {sub} | {r['n']}{unpaired} | {r['wins']} / {r['losses']} / {r['ties']} | {r['p_value']:.3f} | "
                         f"{_num(r['mean_difference'], '+.3f')} | {_num(r['progress_difference'], '+.3f')} | {_num(r['detectable_difference'], '.3f')} |")
    return lines


def _num(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _subsets(table) -> list:
    subs = list(dict.fromkeys(s for subs in table.values() for s in subs))
    return sorted(subs, key=lambda s: s != "all")  # the pooled column first, as the paper's Avg


def side_by_side(tables: Dict[str, Any]) -> list:
    """Table 1's layout: a row per model; per domain the pooled column, then each subset. A cell: success ± spread /
    progress ± spread over seeds (episodes per seed); under it a row of their 95% intervals over episodes."""
    cols = [(d, sub) for d, t in tables.items() for sub in _subsets(t)]
    models = list(dict.fromkeys(m for t in tables.values() for m in t))
    firsts = {d: next(i for i, c in enumerate(cols) if c[0] == d) for d in tables}
    lines = ["| | " + " | ".join(DOMAINS[d] if firsts[d] == i else "" for i, (d, _) in enumerate(cols)) + " |",
             "|---|" + "---|" * len(cols),
             "| model | " + " | ".join(sub for _, sub in cols) + " |"]
    for m in models:
        cells = []
        for d, sub in cols:
            r = tables[d].get(m, {}).get(sub)
            cells.append("-" if r is None else f"{r['success_rate']:.3f} ± {r['success_rate_std']:.3f} / "
                                               f"{r['progress_rate']:.3f} ± {r['progress_rate_std']:.3f} ({r['episodes']})")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
        # a row of its own, so that the cells stay readable and the model row keeps its shape
        lines.append(f"| {m}: 95% CI | " + " | ".join(_ci_cell(tables[d].get(m, {}).get(sub)) for d, sub in cols) + " |")
    return lines


def _ci_cell(r) -> str:
    return "-" if r is None else f"{fmt_ci(r.get('success_ci'))} / {fmt_ci(r.get('progress_ci'))}"


def _detail(table) -> list:
    """Per model and subset; the intervals (over episodes) and the detectable difference follow the seed statistics
    in columns of their own, "-" where a row could not have them (aggregate)."""
    lines = ["| model | subset | episodes/seed | success rate | progress rate | env steps | output errors | invalid-action ratio | format reward | "
             "success 95% CI | progress 95% CI | detectable Δ success |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for model, subs in table.items():
        for sub, r in subs.items():
            extra = " | ".join(f"{r[k]:.3f}" if k in r else "-" for k in ("invalid_action_ratio", "format_reward_mean"))
            lines.append(f"| {model} | {sub} | {r['episodes']} | {r['success_rate']:.3f} ± {r['success_rate_std']:.3f} | "
                         f"{r['progress_rate']:.3f} ± {r['progress_rate_std']:.3f} | {r['env_steps']:.1f} | {r['planner_output_errors']:.1f} | {extra} | "
                         f"{fmt_ci(r.get('success_ci'))} | {fmt_ci(r.get('progress_ci'))} | {_num(r.get('detectable_difference'), '.3f')} |")
    return lines


def _online_lines(online) -> list:
    if not online:
        return []
    per = ", ".join(f"seed {s} {v['generated_tokens']:,}" + (f" (budget {v['token_budget']:,}: the seed's offline SFT->RFT generation)"
                                                             if v["token_budget"] is not None else " (no budget: rft.max_steps)")
                    for s, v in online["per_seed"].items())
    lines = [f"SFT->RFT online (reward.mode=online; overrides: {' '.join(online['overrides']) or 'none'}): generated tokens {per or '-'}"]
    if online["starved"]:
        lines.append("SFT->RFT online starved in " + ", ".join(f"seed {s} at step {v['step']}" for s, v in online["starved"].items()))
    return lines


def markdown(table, out) -> str:
    sft = "one SFT model for all seeds" if out.get("shared_sft") else "SFT per seed"
    lines = [f"seeds: {out['seeds']} ({sft}); RFT action space: {out['rft_action_space']}; eval: {out['eval_splits'] or out['eval_src']}",
             *(["SFT->RFT starved (FilterStarvation, no model; its row averages the other seeds) in "
                + ", ".join(f"seed {s} at step {v['step']}" for s, v in out["starved"].items())] if out.get("starved") else []),
             *_online_lines(out.get("online")), ""]
    lines += [INTERVALS, ""]
    hab = out.get("habitat")
    if not hab:
        return "\n".join(lines + _detail(table) + _paired_part(out, ""))
    lines += [f"EB-Habitat: {hab['episodes_per_subset']} episodes per set generated from {hab['src']} (generator seed "
              f"{hab['generator_seed']}); no EB-Habitat data in SFT or RFT. Cells: success ± spread / progress ± spread "
              "over seeds (episodes per seed).", "",
              *side_by_side({"eb_alfred": table, "eb_habitat": hab["models"]}),
              "", f"{DOMAINS['eb_alfred']}, per subset:", "", *_detail(table),
              "", f"{DOMAINS['eb_habitat']}, per subset:", "", *_detail(hab["models"]),
              *_paired_part(out, f" ({DOMAINS['eb_alfred']})"), *_paired_part(hab, f" ({DOMAINS['eb_habitat']})")]
    return "\n".join(lines)


INTERVALS = ("95% CI: over the episodes (Wilson score for success, a seeded bootstrap for progress), of the per-episode "
             "mean over seeds; ± is the spread over seeds. detectable Δ: the smallest success-rate difference a comparison "
             "on that many episodes detects (alpha 0.05, power 0.8; embrl/evaluation/stats.py detectable_difference).")


def _paired_part(out, where: str) -> list:
    """The paired comparisons of a results dict, when it has them (results from before them do not)."""
    if "paired" not in out:
        return []
    return ["", f"Paired over the same episodes{where}: A wins an episode where its success (mean over seeds) is higher; "
                "p: exact two-sided sign test on the wins and losses (McNemar's exact test).", "", *paired_lines(out["paired"])]
