#!/bin/bash
cd /work/main
echo "start $(date -u +%T) load $(cut -d' ' -f1-3 /proc/loadavg)"
OMP_NUM_THREADS=1 nice -n 5 .venv/bin/robot-dift eval --policy runs/swap/robot-dift-seed0-tiny \
  --tasks button-press-topdown-v3,coffee-button-v3,faucet-open-v3 --episodes 50 --seed 0 --max-steps 250 \
  --batch-episodes 8 --workers 1 --name robot-dift-tiny-swap --out runs/swap/eval-seed0
echo "end $(date -u +%T) load $(cut -d' ' -f1-3 /proc/loadavg)"
