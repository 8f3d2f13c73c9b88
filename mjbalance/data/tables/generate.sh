#!/usr/bin/env bash
# Regenerates the shipped push tables (one core, resumable: rerun to continue after an interruption).
# Order: pinned head chains (they feed Table 1), then contact head, then chest (pinned, contact).
set -euo pipefail
cd "$(dirname "$0")/../../.."
MODELS="one_link two_link three_link four_link"
for m in $MODELS; do
  .venv/bin/mjbalance optimize --model "$m" --foot pinned --kind impulse,constant --sites head \
    --directions +1,-1 --resolution 0.01 --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
done
for m in $MODELS; do
  .venv/bin/mjbalance optimize --model "$m" --foot contact --kind impulse,constant --sites head \
    --directions +1,-1 --resolution 0.02 --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
done
for foot in pinned contact; do
  for m in $MODELS; do
    .venv/bin/mjbalance optimize --model "$m" --foot "$foot" --kind impulse,constant --sites chest \
      --directions +1,-1 --resolution 0.02 --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
  done
done
echo "all tables done"
