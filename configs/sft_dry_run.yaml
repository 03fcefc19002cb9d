# SFT on CPU with the tiny VL model on expert-rendered EB-ALFRED rows (`embrl data sft-expert`).
model:
  path: runs/models/tiny-vl
  kind: qwen2_5_vl
  build_tiny_if_missing: true
  dtype: float32
learner:
  backend: torch
  num_nodes: 1
  num_gpus_per_node: 1
resources:
  use_gpu: false
rft:
  train_batch_size: 8
  micro_train_batch_size: 1
rollout:
  n_samples_per_prompt: 4
sft:
  dataset: runs/data/sft
  output_dir: runs/sft_dry_run
  cutoff_len: 4096
  max_samples: 64
  num_train_epochs: 2
  learning_rate: 1.0e-3
  lr_scheduler: cosine
  warmup_ratio: 0.1
  per_device_batch_size: 2
  grad_accum_steps: 2
  bf16: false
  zero_stage: 0
  image_max_pixels: 12544
  freeze_vision_tower: true
  freeze_multi_modal_projector: true
  eval_fraction: 0.1
logging:
  progress_bar: false
