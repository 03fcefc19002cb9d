# CI's mock-engine integration preset: tiny text Qwen2, 2 mock engines, 1 torch learner rank, CPU.
model:
  path: runs/models/tiny-text
  kind: qwen2
  build_tiny_if_missing: true
  dtype: float32
data:
  src: data/alfred/alfred_subset_train.jsonl
  dataset_dir: runs/data/rft_test
  render_observations: false
  max_samples: 400
rollout:
  backend: mock
  num_engines: 2
  n_samples_per_prompt: 4
  micro_rollout_batch_size: 2
  generate_max_len: 256
  enable_sleep: false
  sync_backend: object_store
  mock:
    accuracy: 0.6
    per_prompt_spread: 0.4
    format_error_rate: 0.05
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
  rollout_batch_size: 8
  train_batch_size: 16
  micro_train_batch_size: 8
  num_episodes: 1
  max_steps: 3
filter:
  enabled: true
logging:
  output_dir: runs/test_cpu
  progress_bar: false
checkpoint:
  save_steps: 2
