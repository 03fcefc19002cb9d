# Ablation of `make repro-smol` on one seed: no online accuracy filter (every group trains); only SFT->RFT is built
# and evaluated. The Makefile passes the main run's SFT model (repro.sft_model=runs/repro_smol/seed0/sft/model); run
# alone, it trains its own SFT first.
base: repro_smol.yaml
filter:
  enabled: false
repro:
  out_dir: runs/repro_smol_no_filter
  seeds: [0]
  models: [sft_rft]
