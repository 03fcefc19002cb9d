# SFT as the paper's Table 3 (LLaMA-Factory): full fine-tune, vision tower and projector frozen.
model:
  path: /models/Qwen2.5-VL-7B-Instruct
  kind: qwen2_5_vl
  build_tiny_if_missing: false
  dtype: bfloat16
  attn_implementation: flash_attention_2
  image_max_pixels: 262144
  # LLaMA-Factory (Table 3's trainer) checkpoints by default: ~6 MB of activations per token over 28 layers
  gradient_checkpointing: true
learner:
  backend: deepspeed
  num_nodes: 1
  num_gpus_per_node: 4
resources:
  use_gpu: true
sft:
  dataset: runs/data/sft
  output_dir: runs/sft_paper
  cutoff_len: 2048
  max_samples: 1000
  num_train_epochs: 3.0
  learning_rate: 1.0e-5
  lr_scheduler: cosine
  warmup_ratio: 0.1
  per_device_batch_size: 1
  grad_accum_steps: 2
  bf16: true
  zero_stage: 3
  image_max_pixels: 262144
  freeze_vision_tower: true
  freeze_multi_modal_projector: true
  freeze_language_model: false
