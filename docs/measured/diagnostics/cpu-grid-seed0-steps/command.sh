#!/bin/bash
# diagnostics of the steps-matched seed-0 arms (cpu-table1 second run): waits for the new Robot-DIFT policy
cd /work/main
while [ ! -f runs/grid/train/robot-dift-21b2c00a/seed0/policy/policy_config.json ] || [ ! -f runs/grid/train/robot-dino-e37f5a42/seed0/policy/policy_config.json ]; do sleep 20; done
date -u; uptime
nice -n 5 .venv/bin/robot-dift diagnose all --tasks button-press-topdown-v3,coffee-button-v3,faucet-open-v3,peg-insert-side-v3 --encoders 'robot-dift=backbone:runs/grid/stage1/robot-dift-anneal-ed64014b/seed0/backbone_ema,dift-n1=encoder:dift@runs/grid/standins/teacher-39b4d738#ensemble_size=1;input_size=64,dift-clean=encoder:dift-clean@runs/grid/standins/teacher-39b4d738#input_size=64,dino=encoder:dinov2@runs/grid/standins/dino-39b4d738,robot-dino=backbone:runs/grid/stage1/robot-dino-anneal-3feb37b2/seed0/backbone_ema,resnet18-gn/policy=policy:runs/grid/train/resnet18-gn-bb2e2fed/seed0/policy,robot-dift/policy=policy:runs/grid/train/robot-dift-21b2c00a/seed0/policy,dift-n1/policy=policy:runs/grid/train/dift-n1-da0abbbe/seed0/policy,dift-clean/policy=policy:runs/grid/train/dift-clean-1938d763/seed0/policy,dino/policy=policy:runs/grid/train/dino-6bcc20fc/seed0/policy,robot-dino/policy=policy:runs/grid/train/robot-dino-e37f5a42/seed0/policy' --out runs/diag/cpu-grid-seed0-steps
date -u; uptime
