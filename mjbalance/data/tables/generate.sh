#!/usr/bin/env bash
# Regenerates the shipped push tables on one core; resumable: rerun it to continue after an interruption.
# Order: pinned head chains (they feed Table 1, 1% frontier, 12 SLSQP iterations), then contact head, then chest
# (pinned, contact) with a 5% frontier and 5 iterations per entry, to fit the whole in about an hour of one core.
set -euo pipefail
cd "$(dirname "$0")/../../.."
MODELS="one_link two_link three_link four_link"
for m in $MODELS; do
  .venv/bin/mjbalance optimize --model "$m" --foot pinned --kind impulse,constant --sites head \
    --directions +1,-1 --resolution 0.01 --maxiter 12 --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
done
for m in $MODELS; do
  .venv/bin/mjbalance optimize --model "$m" --foot contact --kind impulse,constant --sites head \
    --directions +1,-1 --resolution 0.05 --maxiter 5 --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
done
for foot in pinned contact; do
  for m in $MODELS; do
    .venv/bin/mjbalance optimize --model "$m" --foot "$foot" --kind impulse,constant --sites chest \
      --directions +1,-1 --resolution 0.05 --maxiter 5 --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
  done
done
echo "all tables done"
