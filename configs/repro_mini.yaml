# `make repro-mini`: the paper's comparison in miniature, from scratch on 2 CPU cores, 3 seeds in about an hour.
# Per seed: a 2-layer, 128-wide text Qwen2 (base) learns the plan's JSON skeleton from the prompts' tails of 140
# shipped train trajectories (the warm-up), then SFT on their full prompts (SFT); the other half's first 6
# trajectories are the extra data for SFT->SFT (as SFT rows) and SFT->RFT (16 per-step prompts, 30 GRPO steps with
# the accuracy filter). Each model is evaluated interactively (by default the shipped valid_seen subset; the README
# shows EB-ALFRED's six subsets). The 256-wide planner of docs/experiments.md's longer recipe is configs/cpu_planner.yaml.
# (Text, not VL: the symbolic tasks are solvable from the instruction; the VL path is the same code with kind=qwen2_5_vl.)
model:
  path: runs/repro_mini/unused
  kind: qwen2
  dtype: float32
  tiny:
    hidden_size: 128
    num_hidden_layers: 2
    num_attention_heads: 2
    num_key_value_heads: 1
    intermediate_size: 256
data:
  src: data/alfred/alfred_subset_train.jsonl
  render_observations: false
  sft_target: compact
  protocol: embodiedbench
  n_shot: 0
  prompt_max_len: 3600  # EmbodiedBench's action list (", \naction id i: ...") is ~3,100 tokens of the tiny tokenizer (embrl's ~2,600)
  max_samples: 16  # RFT prompts: the extra trajectories' first steps, each visited about 7 times in 30 steps
rollout:
  backend: hf
  num_engines: 2
  n_samples_per_prompt: 4
  micro_rollout_batch_size: 2
  # at 1.0 about 1 sample in 13 of this model parses, at 0.7 about 1 in 4: groups need reward spread to learn
  temperature: 0.7
  generate_max_len: 128
  enable_sleep: false
  sync_backend: object_store
learner:
  backend: torch
  num_nodes: 1
  num_gpus_per_node: 1
  learning_rate: 1.0e-4  # 2e-4 (at temperature 1.0) broke the policy within 2 steps: every sample ran to the length limit
  lr_scheduler: constant
resources:
  use_gpu: false
  num_cpus: 4
  actor_num_cpus: 0.5
rft:
  rollout_batch_size: 4
  train_batch_size: 16
  micro_train_batch_size: 4
  num_episodes: 40
  max_steps: 30
  max_generation_rounds: 24  # 96 groups: at 8 (32 groups) seed 1 kept none at step 1 and the run stopped (FilterStarvation)
filter:
  enabled: true
  # a group passes when its mean accuracy reward is above 0: at this size hardly any sample matches a whole
  # expert plan, so the paper's full-match bounds would keep no group (FilterStarvation)
  metric: mean_accuracy
  lower: 0.001
  upper: 0.99
sft:
  cutoff_len: 4096
  max_samples: null
  num_train_epochs: 2
  learning_rate: 1.0e-3
  lr_scheduler: cosine
  warmup_ratio: 0.05
  per_device_batch_size: 4
  grad_accum_steps: 1
  bf16: false
  zero_stage: 0
  eval_fraction: 0.0
  group_by_prompt: true
eval:
  # EmbodiedBench's protocol, and the models train on it (data.protocol): its per-scene ids and numbering, and its
  # prompt from the files beside repro.eval_splits (not shipped; the Makefile falls back to embrl_v0 without them).
  # No in-context examples (EB-ALFRED uses 10): they would make every SFT and RFT prompt about 2.5x longer on 2 cores
  protocol: embodiedbench
  n_shot: 0
  max_new_tokens: 256
  # a subset's 10 episodes in one batch: under EmbodiedBench's protocol an unreadable plan is asked again (up to the
  # 10-invalid limit), so a weak model makes up to 10 planner calls per episode
  batch_size: 60
logging:
  progress_bar: false
checkpoint:
  save_steps: 1000
repro:
  # Measured 2026-12-18 (embrl/data/target_room.py): the tiny tokenizer writes the expert's compact answers in 251
  # tokens (median; p90 405, max 555 on the shipped train subset), so rollout.generate_max_len=128 cuts 241 of 279
  # and eval.max_new_tokens=256 cuts 139: the recorded tables were run so. Kept for comparability; the check is off.
  max_cut_answers: 1.0
  out_dir: runs/repro_mini
  seeds: [0, 1, 2]
  sft_trajectories: 140
  extra_trajectories: 6
  rft_action_space: eb_alfred  # rft225 is the paper's; a model from scratch cannot carry one vocabulary over to another
  warmup_epochs: 40
  warmup_learning_rate: 2.0e-3
  eval_episodes_per_subset: 10
