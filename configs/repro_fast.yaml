# The fast variant of `make repro-mini` (about 3 minutes on 2 cores; tests/e2e/test_repro_fast.py runs it): the
# same model and stages, one seed, on 60 SFT trajectories and 8 recurring RFT prompts, 20 GRPO steps without the
# filter, and short evaluations, in the CPU prompt (data.prompt_actions=scene). 20 steps raise the training reward
# (format, mostly) from 0.09-0.15 to 0.22-0.45 (seeds 0-2; docs/experiments.md). EB-Habitat's columns: 2 episodes of each of the
# six sets generated from the shipped hand-written families (EmbodiedBench's are not shipped; `make repro-mini` uses them from ../shared).
base: repro_mini.yaml
data:
  protocol: embrl_v0  # EmbodiedBench's prompt files are not shipped: the fast variant (CI) trains and evaluates on embrl's
  # the scene's own actions in the prompt (~1,600 tokens a sample instead of ~2,700): the same stages, 1.6x faster
  # (178 s against ~285 s on 2 idle cores), and RFT learns as clearly (docs/experiments.md)
  prompt_actions: scene
  max_samples: 8  # RFT prompts: the first extra trajectories' steps, visited 10 times in 20 steps
rft:
  max_steps: 20
  max_generation_rounds: 4
filter:
  enabled: false  # a few steps at accuracy ~0 would starve the filter; 20 steps of format learning test the loop
eval:
  protocol: embrl_v0
  max_new_tokens: 24
repro:
  out_dir: runs/repro_fast
  seeds: [0]
  sft_trajectories: 60
  eval_episodes_per_subset: 2
  habitat_src: tests/fixtures/habitat
  habitat_episodes_per_subset: 2
