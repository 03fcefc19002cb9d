# One machine, CPU, tiny random-weight Qwen2.5-VL built locally, a few GRPO steps with the hf engine.
model:
  path: runs/models/tiny-vl
  kind: qwen2_5_vl
  build_tiny_if_missing: true
  dtype: float32
data:
  src: data/alfred/alfred_subset_train.jsonl
  dataset_dir: runs/data/rft_dry_run
  prompt_template: rft
  prompt_max_len: 3000
  max_samples: 256
rollout:
  backend: hf
  num_engines: 2
  n_samples_per_prompt: 4
  micro_rollout_batch_size: 4
  temperature: 1.0
  generate_max_len: 48
  enable_sleep: false
  sync_backend: object_store
learner:
  backend: torch
  num_nodes: 1
  num_gpus_per_node: 1
  bf16: false
  learning_rate: 1.0e-5
  lr_scheduler: constant
resources:
  use_gpu: false
  num_cpus: 4
  actor_num_cpus: 0.5
rft:
  rollout_batch_size: 2
  train_batch_size: 8
  micro_train_batch_size: 4
  num_episodes: 1
  max_steps: 3
  max_generation_rounds: 4
filter:
  # random weights rarely match the expert: a real filter would starve; the dry run shows the loop
  enabled: false
logging:
  output_dir: runs/dry_run
checkpoint:
  save_steps: 3
