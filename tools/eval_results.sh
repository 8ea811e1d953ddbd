#!/bin/bash
# Evaluate the reported checkpoints (docs/results.md). Run from the repository root.
set -e
C=.venv/bin/contactart
for m in estimator ancsh; do
  $C eval runs/$m data/train5 --at v1 --split test --out runs/$m/eval-test > runs/logs/eval-$m-test.log 2>&1
  $C eval runs/$m data/partnet5 --at v1 --split all --category laptop --category microwave --category drawer \
     --out runs/$m/eval-partnet5 > runs/logs/eval-$m-partnet5.log 2>&1
done
