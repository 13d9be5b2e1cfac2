#!/usr/bin/env bash
# Incremental learning: two experts trained separately, on their own, composed with manual weights.
# Neither expert ever saw the other; the composed policy is evaluated without any joint training.
set -euo pipefail
consensus collect --task occluded-marker --episodes 20 --out demos.h5
consensus train-expert --modality rgb --data demos.h5 --out rgb.st          # vision expert
consensus train-expert --modality tactile --data demos.h5 --out tac.st      # touch expert, trained later/elsewhere
consensus compose rgb.st tac.st --weights 0.5,0.5 --out policy.json         # bind them: no training
consensus inspect policy.json
consensus rollout policy.json --episodes 10 --seed 1000 --out composed.json
consensus rollout rgb.st --episodes 10 --seed 1000 --out rgb_only.json      # the vision expert alone
