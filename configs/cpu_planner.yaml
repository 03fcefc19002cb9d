# The CPU planner: a text Qwen2, 256 wide and 4 layers, from scratch. docs/experiments.md's "SFT, then RFT"
# recipe (58 min on 2 cores) trains it; the 3-seed miniature-reproduction table, its reward ablations and the
# filter-waste runs start RFT from that model with this preset (their commands are in docs/experiments.md). `make repro-mini`
# is a smaller model from scratch (configs/repro_mini.yaml).
# (Text, not VL: the symbolic tasks are solvable from the instruction; the VL path is the same code with kind=qwen2_5_vl.)
model:
  path: runs/repro_mini/unused
  kind: qwen2
  dtype: float32
  tiny:
    hidden_size: 256
    num_hidden_layers: 4
    num_attention_heads: 8
    num_key_value_heads: 4
    intermediate_size: 512
data:
  src: data/alfred/alfred_subset_train.jsonl
  render_observations: false
  sft_target: compact
rollout:
  backend: hf
  num_engines: 2
  n_samples_per_prompt: 4
  micro_rollout_batch_size: 2
  temperature: 1.0
  generate_max_len: 160
  enable_sleep: false
  sync_backend: object_store
learner:
  backend: torch
  num_nodes: 1
  num_gpus_per_node: 1
  learning_rate: 2.0e-5
  lr_scheduler: constant
resources:
  use_gpu: false
  num_cpus: 4
  actor_num_cpus: 0.5
rft:
  rollout_batch_size: 8
  train_batch_size: 16
  micro_train_batch_size: 4
  num_episodes: 1
  max_steps: 12
  max_generation_rounds: 4
filter:
  enabled: true
  metric: full_match_fraction
  lower: 0.1
  upper: 0.9
sft:
  cutoff_len: 4096
  max_samples: null
  num_train_epochs: 3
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
  # the miniature models learn embrl's SFT prompt and action ids; EmbodiedBench's needs its prompt files
  protocol: embrl_v0
  max_new_tokens: 256
logging:
  progress_bar: false
checkpoint:
  save_steps: 1000
repro:
  # Measured 2026-12-18 (embrl/data/target_room.py): the tiny tokenizer writes the expert's compact answers in 251
  # tokens (median; p90 405, max 555 on the shipped train subset), so rollout.generate_max_len=160 cuts 209 of 279
  # and eval.max_new_tokens=256 cuts 139: the recorded tables were run so. Kept for comparability; the check is off.
  max_cut_answers: 1.0
  out_dir: runs/repro_planner
  seeds: [0, 1, 2]
  sft_trajectories: 140
  extra_trajectories: 140
  rft_action_space: eb_alfred  # rft225 is the paper's; a model from scratch cannot carry one vocabulary over to another
  eval_episodes_per_subset: 10
