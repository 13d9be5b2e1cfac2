#!/usr/bin/env bash
# Incremental learning: two experts trained separately, on their own, composed with manual weights.
# Neither expert ever saw the other; the composed policy is evaluated without any joint training.
#   bash examples/incremental_composition.sh            # in an empty folder; a few minutes on 2 cores
# Smaller or larger: EPISODES=4 STEPS=20 SIZE=tiny EVAL=1 TIME_LIMIT=2 bash examples/incremental_composition.sh
set -euo pipefail
EPISODES=${EPISODES:-20} STEPS=${STEPS:-600} SIZE=${SIZE:-small} EVAL=${EVAL:-10}
LIMIT=${TIME_LIMIT:+--time-limit $TIME_LIMIT}
consensus collect --task occluded-marker --episodes "$EPISODES" --out demos.h5
consensus train-expert --modality rgb --data demos.h5 --out rgb.st --steps "$STEPS" --size "$SIZE"      # vision expert
consensus train-expert --modality tactile --data demos.h5 --out tac.st --steps "$STEPS" --size "$SIZE"  # touch expert, trained later/elsewhere
consensus compose rgb.st tac.st --weights 0.5,0.5 --out policy.json         # bind them: no training
consensus inspect policy.json
consensus rollout policy.json --episodes "$EVAL" --seed 1000 --out composed.json $LIMIT
consensus rollout rgb.st --episodes "$EVAL" --seed 1000 --out rgb_only.json $LIMIT   # the vision expert alone
