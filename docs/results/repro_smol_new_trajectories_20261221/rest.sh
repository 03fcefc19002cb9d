#!/usr/bin/env bash
# After run.sh: SFT->SFT and SFT->RFT from the model of run.sh (repro.sft_model), on the preset's 16 extra
# trajectories (pick_trajectories.py kept the shipped subset out of the 100, so none of them was trained on), each evaluated on
# the same 30 spread episodes, seed 0. RFT_STEPS (default the preset's 6) bounds the RFT stage. The same command as
# seed1.sh, narrowed to seed 0 and those two models.
SEEDS=0 MODELS=sft_sft,sft_rft exec bash "$(dirname "$0")/seed1.sh"
