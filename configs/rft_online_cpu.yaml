# Online multi-turn RFT on CPU (README "Online multi-turn RFT"): whole EB-ALFRED episodes in the loop, played by 2
# environment workers against 2 mock engines (a scripted planner whose accuracy rises with the policy version),
# a tiny text Qwen2 learner trained on the planner turns of each trajectory. Shipped data only.
model:
  path: runs/models/tiny-text
  kind: qwen2
  build_tiny_if_missing: true
  dtype: float32
data:
  src: data/alfred/alfred_subset_train.jsonl
  # a whole turn's context: the ~2,800-token EB-ALFRED prompt (tiny tokenizer) plus earlier turns and feedback
  prompt_max_len: 4096
  overlong: truncate
reward:
  mode: online
  progress_weight: 0.2
  turn_format_weight: 0.2
online:
  num_env_workers: 2
  env_num_cpus: 0.25
  max_tasks: 64
  protocol: embodiedbench
  max_env_steps: 30
  max_invalid_actions: 10
rollout:
  backend: mock
  num_engines: 2
  n_samples_per_prompt: 4
  generate_max_len: 256
  enable_sleep: false
  sync_backend: object_store
  mock:
    accuracy: 0.5
    per_prompt_spread: 0.3
    format_error_rate: 0.1
    learn_rate: 0.02
learner:
  backend: torch
  num_nodes: 1
  num_gpus_per_node: 1
  bf16: false
  learning_rate: 1.0e-4
  lr_scheduler: constant
resources:
  use_gpu: false
  num_cpus: 4
  actor_num_cpus: 0.5
rft:
  rollout_batch_size: 4
  train_batch_size: 8
  micro_train_batch_size: 4
  num_episodes: 1
  max_steps: 3
  max_generation_rounds: 8
filter:
  # a group whose episodes all succeed or all fail carries no signal
  enabled: true
  metric: full_match_fraction
  lower: 0.1
  upper: 0.9
logging:
  output_dir: runs/rft_online_cpu
  progress_bar: false
checkpoint:
  save_steps: 2
