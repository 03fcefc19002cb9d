"""EB-Habitat episodes generated from the Language Rearrangement task families (instructions.yaml) and the scene,
category and receptacle groups of dataset.yaml, read from the user's copy of EmbodiedBench's habitat configs
(embrl does not ship them). EmbodiedBench's own episodes are Habitat pickles that are not available, so each
evaluation set is drawn here, seeded and deterministic, from the families whose tags feed it; every episode
carries its expert plan, translated from the family's solution_template and checked in the world."""

from __future__ import annotations

import json
import os
import random
import re
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import yaml

from embrl.envs.habitat_env import HabitatEnv
from embrl.envs.habitat_world import ARTICULATED, BY_HANDLE, BY_MARKER, RECEPTACLES, Condition, HabitatScene

EVAL_SUBSETS = ("base", "common_sense", "complex_instruction", "spatial_relationship", "visual_appearance", "long_horizon")
TRAIN = "train"
EPISODES_PER_SUBSET = 50
TRAIN_EPISODES = 400
# Each evaluation set's families, by tag; `base` is the v2_train families in their eval-language phrasing, and
# complex_instruction adds the families' `distraction` phrasings to the conditional ones.
SUBSET_TAGS = {
    "common_sense": "v2_eval_semantic_activity",
    "complex_instruction": "v2_eval_cond",
    "spatial_relationship": "v2_eval_spatial",
    "visual_appearance": "v2_eval_semantic_visual",
    "long_horizon": "v2_eval_longer",
}
EVAL_SCENE_SPLITS = ("scene_val_split", "scene_test_split")
TRAIN_SCENE_SPLITS = ("scene_train_split",)
CLUTTER = (4, 8)  # distractor objects per episode, besides the family's own
_SLOT = re.compile(r"`(\w+)`")
_CALL = re.compile(r"^\s*(\w+)\((.*)\)\s*$")


class HabitatDataError(ValueError):
    pass


class GenerationError(ValueError):
    pass


@dataclass
class Family:
    fid: str
    tags: List[str]
    lang: Dict[str, List[str]]
    solution: List[str]
    goal_expr: dict
    receps: Dict[str, dict]
    objects: Dict[str, dict]
    semantics: Dict[str, dict]
    start_preds: List[str]
    weight: int


@dataclass
class HabitatData:
    src: str
    families: Dict[str, Family]
    skipped: Dict[str, str]  # family id -> why it cannot make episodes
    category_groups: Dict[str, List[str]]
    recep_groups: Dict[str, List[str]]  # group name -> receptacle keys
    scene_splits: Dict[str, List[str]]
    name_mappings: Dict[str, str]
    max_per_recep: Dict[str, int]
    open_at_start: Dict[str, bool]
    examples: List[str] = field(default_factory=list)


@dataclass
class HabitatEpisode:
    uid: str
    task_type: str  # the family id
    subset: str
    instruction: str
    scene: HabitatScene
    goal: List[Condition]
    expert_actions: List[str]
    bindings: Dict[str, str]
    lang_key: str

    def make_env(self, max_steps: int = 30, max_invalid: int = 10, render: bool = True, protocol: str = "embrl_v0") -> HabitatEnv:
        # the relevant entities: the goal's and every sampled one (dataset_validator.py 415-420)
        return HabitatEnv(self.scene, self.goal, self.instruction, max_steps, max_invalid, render, protocol,
                          self.expert_actions, set(self.bindings.values()))


# ------------------------------------------------------------------------------------------------- reading


def _read_yaml(path: str) -> dict:
    if not os.path.isfile(path):
        raise HabitatDataError(f"EB-Habitat data file not found: {path}")
    with open(path) as f:
        data = yaml.safe_load(f)
    if not isinstance(data, dict):
        raise HabitatDataError(f"{path}: expected a mapping at the top level")
    return data


def _unsupported(f: Family) -> Optional[str]:
    if not f.solution:
        return "no solution_template (no expert plan)"
    g = f.goal_expr
    if g.get("expr_type") != "AND" or g.get("quantifier") not in (None, "EXISTS"):
        return f"goal_expr {g.get('expr_type')}/{g.get('quantifier')} (only AND, optionally EXISTS, is grounded)"
    if any(not isinstance(s, str) for s in g.get("sub_exprs", [])):
        return "a nested goal expression"
    return None


def _family(fid: str, raw: dict, path: str) -> Family:
    if not isinstance(raw, dict):
        raise HabitatDataError(f"{path}: family '{fid}' is not a mapping")
    for key in ("lang", "goal_expr"):
        if key not in raw:
            raise HabitatDataError(f"{path}: family '{fid}' has no '{key}'")
    lang = {k: list(v or []) for k, v in (raw.get("lang") or {}).items()}
    return Family(fid, list(raw.get("tags") or []), lang, list(raw.get("solution_template") or []), raw["goal_expr"],
                  dict(raw.get("sampled_receps") or {}), dict(raw.get("sampled_objects") or {}),
                  dict(raw.get("semantics") or {}), list(raw.get("start_preds") or []), int(raw.get("overweight_freq", 1)))


def _open_at_start(ds: dict) -> Dict[str, bool]:
    """Which doors and drawers dataset.yaml's ao_state_samplers open (the link each push-point marker sits on)."""
    link_of = {m["name"]: (m.get("params") or {}).get("link") for m in ds.get("markers") or []}
    opened_links, fridge_open = set(), False
    for sampler in ds.get("ao_state_samplers") or []:
        for ao in sampler.get("params") or []:
            joints = [j[0] for j in ao.get("joint_states") or []]
            if ao.get("ao_handle") == "fridge" and joints:
                fridge_open = True
            opened_links |= set(joints)
    out = {}
    for part, marker in ARTICULATED.items():
        out[part] = fridge_open if part == "refrigerator" else link_of.get(marker) in opened_links
    return out


def load_habitat(src: str) -> HabitatData:
    if not src or not os.path.isdir(src):
        raise HabitatDataError(f"'eval.habitat_src' must be EmbodiedBench's habitat config directory (instructions.yaml, "
                               f"dataset.yaml, habitat_examples.json); not a directory: {src}")
    ipath, dpath = os.path.join(src, "instructions.yaml"), os.path.join(src, "dataset.yaml")
    ins, ds = _read_yaml(ipath), _read_yaml(dpath)
    if not isinstance(ins.get("instructions"), dict):
        raise HabitatDataError(f"{ipath}: no 'instructions' mapping of task families")
    families, skipped = {}, {}
    for fid, raw in ins["instructions"].items():
        fam = _family(str(fid), raw, ipath)
        why = _unsupported(fam)
        if why:
            skipped[fam.fid] = why
        else:
            families[fam.fid] = fam
    cats = {name: list(g.get("included") or []) for name, g in (ds.get("category_groups") or {}).items()}
    receps = {}
    for rs in ds.get("receptacle_sets") or []:
        keys = []
        for handle in rs.get("included_receptacle_substrings") or []:
            if handle not in BY_HANDLE:
                raise HabitatDataError(f"{dpath}: receptacle set '{rs.get('name')}' names '{handle}', not a receptacle of embrl's apartment")
            keys.append(BY_HANDLE[handle])
        receps[rs["name"]] = keys
    scenes = {s["name"]: list(s.get("included_substrings") or []) for s in ds.get("scene_sets") or []}
    for need in EVAL_SCENE_SPLITS + TRAIN_SCENE_SPLITS:
        if not scenes.get(need):
            raise HabitatDataError(f"{dpath}: scene_sets has no '{need}' with scenes")
    caps = {BY_HANDLE[h]: int(n) for h, n in ds.get("max_objects_per_receptacle") or [] if h in BY_HANDLE}
    examples = []
    epath = os.path.join(src, "habitat_examples.json")
    if os.path.isfile(epath):
        with open(epath) as f:
            examples = json.load(f)
        if not isinstance(examples, list) or not all(isinstance(x, str) for x in examples):
            raise HabitatDataError(f"{epath}: expected a JSON list of example strings")
    return HabitatData(src, families, skipped, cats, receps, scenes, dict(ins.get("name_mappings") or {}), caps,
                       _open_at_start(ds), examples)


# ------------------------------------------------------------------------------------------------- sources


def subset_sources(data: HabitatData, subset: str) -> List[Tuple[str, str]]:
    """(family id, language key) pairs that feed one set."""
    fams = data.families.values()
    if subset == TRAIN:
        return [(f.fid, "train") for f in fams if "v2_train" in f.tags]
    if subset == "base":
        return [(f.fid, "eval") for f in fams if "v2_train" in f.tags and f.lang.get("eval")]
    if subset not in SUBSET_TAGS:
        raise HabitatDataError(f"unknown EB-Habitat subset '{subset}' (one of {', '.join(EVAL_SUBSETS + (TRAIN,))})")
    out = [(f.fid, "eval") for f in fams if SUBSET_TAGS[subset] in f.tags]
    if subset == "complex_instruction":
        out += [(f.fid, "distraction") for f in fams if f.lang.get("distraction")]
    return out


def allocate(weights: Sequence[int], n: int) -> List[int]:
    """n split in proportion to the weights, largest remainders first (ties to the earlier source)."""
    total = sum(weights)
    exact = [n * w / total for w in weights]
    counts = [int(x) for x in exact]
    order = sorted(range(len(weights)), key=lambda i: (-(exact[i] - counts[i]), i))
    for i in order[: n - sum(counts)]:
        counts[i] += 1
    return counts


# ------------------------------------------------------------------------------------------------- sampling


def _lang_name(data: HabitatData, value: str) -> str:
    handle = RECEPTACLES[value].handle if value in RECEPTACLES else value
    return data.name_mappings.get(handle, value)


def _templates(f: Family, lang_key: str, rng: random.Random) -> Tuple[List[str], Dict[str, str]]:
    """The phrasings to draw from and the slot values they fix: the family's own, or (for families phrased only
    through `semantics`) one semantic variant's. A language key the family lacks falls back to `train`."""
    own = f.lang.get(lang_key) or (f.lang.get("train") if lang_key != "distraction" else None)
    if own:
        return own, {}
    if not f.semantics:
        raise GenerationError(f"family {f.fid}: no '{lang_key}' or 'train' instructions")
    name = rng.choice(sorted(f.semantics))
    sem = f.semantics[name]
    fixed = {}
    for slot, vals in (sem.get("match_objs") or {}).items():
        v = rng.choice(list(vals))
        fixed[slot] = BY_HANDLE.get(v, v)
    texts = (sem.get("lang") or {}).get(lang_key) or (sem.get("lang") or {}).get("train")
    if not texts:
        raise GenerationError(f"family {f.fid}: semantic variant {name} has no instructions")
    return list(texts), fixed


def _differ(spec_by_slot: Dict[str, dict], slot: str) -> List[str]:
    """Slots this one must differ from, in either direction of not_equal."""
    out = list(spec_by_slot[slot].get("not_equal") or [])
    out += [s for s, spec in spec_by_slot.items() if slot in (spec.get("not_equal") or [])]
    return out


def _bind(data: HabitatData, f: Family, split: str, fixed: Dict[str, str], rng: random.Random) -> Dict[str, str]:
    b = dict(fixed)
    for slot in [s for s in f.receps if s not in b]:
        spec = f.receps[slot]
        group = data.recep_groups.get(spec.get("type"))
        if group is None:
            raise GenerationError(f"family {f.fid}: receptacle slot '{slot}' has unknown type '{spec.get('type')}'")
        avoid = {b[s] for s in _differ(f.receps, slot) if s in b}
        choices = [k for k in group if k not in avoid]
        if not choices:
            raise GenerationError(f"family {f.fid}: no receptacle left for slot '{slot}'")
        b[slot] = rng.choice(choices)
    for slot in [s for s in f.objects if s not in b]:
        spec = f.objects[slot]
        group_name = (spec.get("types") or {}).get(split)
        if group_name not in data.category_groups:
            raise GenerationError(f"family {f.fid}: object slot '{slot}' has no known '{split}' category group ({group_name})")
        avoid = {b[s] for s in _differ(f.objects, slot) if s in b} | {b[s] for s in f.objects if s in b}
        choices = [c for c in data.category_groups[group_name] if c not in avoid]
        if not choices:
            raise GenerationError(f"family {f.fid}: no object category left for slot '{slot}'")
        b[slot] = rng.choice(choices)
    return b


def _scene(data: HabitatData, f: Family, b: Dict[str, str], scene_id: str, lang_key: str,
           rng: random.Random) -> Optional[HabitatScene]:
    objects: Dict[str, str] = {}
    for slot, spec in f.objects.items():
        where = b.get(spec.get("recep", ""))
        if where is None:
            avoid = b.get(spec.get("not_recep", ""))
            where = rng.choice([k for k in data.recep_groups["open_air_receps"] if k != avoid])
        objects[b[slot]] = where
    if lang_key == "distraction" and "apple" not in objects:
        objects["apple"] = "sofa"  # the distraction phrasings speak of an apple on the sofa: make it true
    counts: Dict[str, int] = {}
    for where in objects.values():
        counts[where] = counts.get(where, 0) + 1
    if any(n > data.max_per_recep.get(k, 99) for k, n in counts.items()):
        return None
    spots = data.recep_groups["open_air_receps"]
    pool = [c for c in data.category_groups.get("all_cats", []) if c not in objects]
    for cat in rng.sample(pool, min(len(pool), rng.randint(*CLUTTER))):
        free = [k for k in spots if counts.get(k, 0) < data.max_per_recep.get(k, 99)]
        where = rng.choice(free)
        objects[cat] = where
        counts[where] = counts.get(where, 0) + 1
    parts = dict(data.open_at_start)
    for pred in f.start_preds:
        c = _ground(pred, b, {}, f.fid)
        if c.pred not in ("opened_fridge", "closed_fridge", "opened_cab", "closed_cab"):
            raise GenerationError(f"family {f.fid}: start predicate '{pred}' is not a door or drawer state")
        parts[c.args[0]] = c.pred.startswith("opened")
    return HabitatScene(scene_id, objects, parts)


def _arg(token: str, b: Dict[str, str], variables: Dict[str, str], fid: str) -> str:
    token = token.strip().strip("`")
    if token in variables:
        return b[variables[token]]
    if token in b:
        return b[token]
    if token in BY_MARKER:
        return BY_MARKER[token]
    if token in BY_HANDLE:
        return BY_HANDLE[token]
    raise GenerationError(f"family {fid}: '{token}' is neither a slot, a variable nor a known marker")


def _ground(expr: str, b: Dict[str, str], variables: Dict[str, str], fid: str) -> Condition:
    m = _CALL.match(expr)
    if not m:
        raise GenerationError(f"family {fid}: cannot read the predicate '{expr}'")
    pred, raw = m.group(1), [a for a in m.group(2).split(",") if a.strip()]
    args = tuple(_arg(a, b, variables, fid) for a in raw)
    if pred == "robot_at" and args and args[0] not in RECEPTACLES and args[0] not in ARTICULATED:
        pred = "robot_at_obj"  # robot_at(X) of an object: near the receptacle it lies on
    if pred in ("in",):
        pred = "inside"
    try:
        return Condition(pred, args)
    except ValueError as e:
        raise GenerationError(f"family {fid}: {e}") from e


def goal_conditions(f: Family, b: Dict[str, str]) -> List[Condition]:
    variables = {i["name"]: i["expr_type"] for i in f.goal_expr.get("inputs") or []}
    return [_ground(s, b, variables, f.fid) for s in f.goal_expr.get("sub_exprs") or []]


def expert_plan(f: Family, b: Dict[str, str]) -> List[str]:
    """solution_template -> EB-Habitat action names."""
    out = []
    for step in f.solution:
        m = re.match(r"^pick_`(\w+)`\(\)$", step.strip())
        if m:
            out.append(f"pick up the {b[m.group(1)]}")
            continue
        m = _CALL.match(step)
        if not m:
            raise GenerationError(f"family {f.fid}: cannot read the solution step '{step}'")
        skill, target = m.group(1), _arg(m.group(2), b, {}, f.fid)
        if skill == "nav":
            out.append("navigate to the " + (RECEPTACLES[target].action_name if target in RECEPTACLES else
                                              "refrigerator push point" if target == "refrigerator" else target))
        elif skill == "place":
            out.append(f"place at the {RECEPTACLES[target].action_name}")
        elif skill in ("open_fridge", "open_cab", "close_fridge", "close_cab"):
            out.append(f"{skill.split('_')[0]} the {target}")
        else:
            raise GenerationError(f"family {f.fid}: unknown skill '{skill}' in '{step}'")
    return out


def check_expert(ep: HabitatEpisode) -> None:
    """The plan must run without an invalid action, and the goal must first hold after its last action."""
    env = ep.make_env(max_steps=10_000, max_invalid=1, render=False)
    if env.success:
        raise GenerationError(f"{ep.uid}: the goal already holds at the start")
    for i, a in enumerate(ep.expert_actions):
        _, _, done, info = env.step(a)
        if not info["last_action_success"]:
            raise GenerationError(f"{ep.uid}: expert action {i} '{a}' is invalid: {info['env_feedback']}")
        if done and i < len(ep.expert_actions) - 1:
            raise GenerationError(f"{ep.uid}: the goal holds after action {i}, before the plan ends")
    if not env.success:
        raise GenerationError(f"{ep.uid}: the expert plan ends before the goal holds")


def make_episode(data: HabitatData, fid: str, lang_key: str, subset: str, index: int, seed: int = 0) -> HabitatEpisode:
    f = data.families[fid]
    split = TRAIN if subset == TRAIN else "eval"
    scenes = [s for name in (TRAIN_SCENE_SPLITS if split == TRAIN else EVAL_SCENE_SPLITS) for s in data.scene_splits[name]]
    for attempt in range(100):
        rng = random.Random(f"{seed}/{subset}/{fid}/{lang_key}/{index}/{attempt}")
        texts, fixed = _templates(f, lang_key, rng)
        b = _bind(data, f, split, fixed, rng)
        scene = _scene(data, f, b, rng.choice(scenes), lang_key, rng)
        if scene is None:
            continue  # over a receptacle's capacity (dataset.yaml's max_objects_per_receptacle): draw again
        instruction = _SLOT.sub(lambda m: _lang_name(data, b[m.group(1)]) if m.group(1) in b else m.group(0), rng.choice(texts))
        ep = HabitatEpisode(f"{fid}-{lang_key}-{index:03d}", fid, subset, instruction.strip(), scene,
                            goal_conditions(f, b), expert_plan(f, b), b, lang_key)
        check_expert(ep)
        return ep
    raise GenerationError(f"family {fid}: no episode within the receptacles' capacities after 100 draws")


def generate(data: HabitatData, subset: str, n: Optional[int] = None, seed: int = 0) -> List[HabitatEpisode]:
    """One set: n episodes (50 for an evaluation set, 400 for train) shared among its sources (equally for an evaluation set;
    by overweight_freq for the train set, as LLaRP samples training families), in a seeded order."""
    sources = subset_sources(data, subset)
    if not sources:
        raise HabitatDataError(f"{data.src}: no task family with a solution_template feeds '{subset}'")
    if n is None:
        n = TRAIN_EPISODES if subset == TRAIN else EPISODES_PER_SUBSET
    weights = [data.families[fid].weight if subset == TRAIN else 1 for fid, _ in sources]
    episodes = []
    for (fid, lang_key), count in zip(sources, allocate(weights, n)):
        episodes += [make_episode(data, fid, lang_key, subset, i, seed) for i in range(count)]
    random.Random(f"{seed}/{subset}/order").shuffle(episodes)
    return episodes


def count_table(sets: Dict[str, List[HabitatEpisode]]) -> Dict[str, Dict[str, int]]:
    """subset -> family (with its language key when not eval) -> episodes."""
    out: Dict[str, Dict[str, int]] = {}
    for name, eps in sets.items():
        row: Dict[str, int] = {}
        for ep in eps:
            key = ep.task_type if ep.lang_key in ("eval", "train") else f"{ep.task_type} ({ep.lang_key})"
            row[key] = row.get(key, 0) + 1
        out[name] = dict(sorted(row.items()))
    return out
