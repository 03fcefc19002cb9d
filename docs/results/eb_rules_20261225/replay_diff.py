"""Replay-diff: embrl's recorded planner messages (eval.record_calls) against EmbodiedBench's own
VLMPlanner.process_prompt, read from YOUR EmbodiedBench checkout and fed the same actions, examples, instruction and
history. Usage: python replay_diff.py EMBODIEDBENCH_REPO [SHARED_DATA_DIR]  (nothing of EmbodiedBench is shipped)."""
import ast, json, os, sys, glob
from embrl.config import load_config
from embrl.evaluation.runner import evaluate
from embrl.evaluation.policies import ExpertPolicy

src = open(os.path.join(sys.argv[1], "embodiedbench", "planner", "vlm_planner.py")).read()
tree = ast.parse(src)
fns = {}
for node in ast.walk(tree):
    if isinstance(node, ast.FunctionDef) and node.name in ("process_prompt", "get_availabel_action_prompt"):
        fns[node.name] = ast.get_source_segment(src, node)
ns = {}
for code in fns.values():
    exec("import textwrap\n" + __import__("textwrap").dedent(code), ns)

class EBPlanner:  # the attributes process_prompt reads
    process_prompt = ns["process_prompt"]
    get_availabel_action_prompt = ns["get_availabel_action_prompt"]

DATA = sys.argv[2] if len(sys.argv) > 2 else os.path.join(os.path.dirname(__file__), "..", "..", "..", "..", "shared", "data")
SH = os.path.join(DATA, "embodiedbench")
system = open(f"{SH}/eb_alfred_system_prompt.txt").read()
ex = json.load(open(f"{SH}/eb_alfred_examples.json")); lh = json.load(open(f"{SH}/eb_alfred_long_horizon_examples.json"))

class Reader:
    name = "model"
    def __init__(self): self.expert = ExpertPolicy()
    def plan(self, states):
        out = []
        for st in states:
            st.message()
            INPUTS[(st.subset, int(st.key.rsplit("/", 1)[1]), st.planner_steps + 1)] = (
                list(st.env.action_space.actions), st.episode.instruction, [[h["action_id"], h["env_feedback"]] for h in st.history])
            if st.planner_steps == 0:  # a failing first plan, so that later calls carry history
                pid = st.env.action_space.id_of("place at the sofa" if st.template == "eb_habitat" else "put down the object in hand")
                out.append(json.dumps({"visual_state_description": "", "reasoning_and_reflection": "", "language_plan": "",
                                       "executable_plan": [{"action_id": pid, "action_name": "x"}]}))
            else:
                out.append(self.expert.plan([st])[0])
        return out

total = same = 0
INPUTS = {}
HAB = os.path.join(SH, "habitat")
for domain, vision in ((d, v) for d in ("eb_alfred", "eb_habitat") for v in (False, True)):
    out = f"runs/replay_diff_{domain}_{int(vision)}"
    if domain == "eb_alfred":
        over = [f"eval.src={DATA}/alfred/alfred_valid_seen.jsonl", f"eval.splits={SH}/eb_alfred_splits.json", f"eval.prompt_dir={SH}",
                "eval.episode_pick=spread"]
    else:  # EB-Habitat: the same VLMPlanner with its own system prompt and examples (eb_habitat_evaluator.py 7-22, 68)
        over = ["eval.domain=eb_habitat", f"eval.habitat_src={HAB}"]
    cfg = load_config(None, over + [f"eval.out={out}", "eval.max_episodes=2", "eval.record_calls=null"])
    res = evaluate(cfg, policy=Reader(), with_image=vision)
    for path in sorted(glob.glob(f"{out}/calls/*/*.jsonl")):
        sub = path.split("/")[-2]
        rec = json.load(open(path.replace("/calls/", "/episodes/").replace(".jsonl", ".json")))
        calls = [json.loads(l) for l in open(path)]
        p = EBPlanner()
        p.n_shot, p.language_only, p.chat_history, p.use_feedback = 10, not vision, False, True
        if domain == "eb_habitat":
            p.system_prompt = open(os.path.join(HAB, "eb_habitat_system_prompt.txt")).read()
            p.examples = json.load(open(os.path.join(HAB, "habitat_examples.json")))
        else:
            p.system_prompt, p.examples = system, (lh if sub == "long_horizon" else ex)
        hist = []
        for c in calls:
            text = [x for x in c["message"][0]["content"] if x["type"] == "text"][0]["text"]
            total += 1
            actions, instruction, fb = INPUTS[(sub, rec["index"], c["call"])]
            assert [[h["action_id"], h["env_feedback"]] for h in rec["trajectory"]][:len(fb)] == fb  # the record's own history
            p.actions = actions
            p.available_action_str = p.get_availabel_action_prompt(p.actions)
            want = p.process_prompt(instruction, prev_act_feedback=fb)
            same += want == text
            if want != text:
                import difflib
                print(sub, rec["index"], c["call"], "DIFF", list(difflib.unified_diff(want.splitlines(), text.splitlines(), lineterm="", n=0))[:6])
            if vision:
                assert c["message"][0]["content"][0]["type"] == "image", c["message"][0]["content"][0]["type"]
print(f"{same}/{total} recorded prompts (EB-ALFRED and EB-Habitat) identical to EmbodiedBench's process_prompt")
