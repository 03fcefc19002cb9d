# Ablation of `make repro-smol` on one seed: the linear accuracy curve n/k instead of the progressive n(n+1)/(k(k+1)),
# SFT->RFT only, from the main run's SFT model (see repro_smol_no_filter.yaml).
base: repro_smol.yaml
reward:
  accuracy_curve: linear
repro:
  out_dir: runs/repro_smol_linear
  seeds: [0]
  models: [sft_rft]
