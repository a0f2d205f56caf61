#!/usr/bin/env bash
# Continue the nano-v2 training campaign (docs/model_card.md) from its packed checkpoint.
#
#   training/continue.sh            regenerate runs/synth200 if missing, then resume, niced
#   training/continue.sh pack       pack runs/nano-v2's last checkpoint into training/nano-v2
#
# The data is deterministic under its seed (about 15 minutes on 2 cores); the run resumes from
# its last checkpoint with the schedule, data order and RNG it had.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
RUN=runs/nano-v2
if [ "${1:-}" = pack ]; then
    $BIN/python -c "from drivemamba.train.trainer import pack_run, plot_loss_curve as plot; from pathlib import Path
out = pack_run('$RUN', 'training/nano-v2'); plot(out / 'log.csv', out / 'loss.png')"
    exit 0
fi
if [ ! -f runs/synth200/v1.0-drivemamba/sample.json ]; then
    $BIN/drivemamba generate --out runs/synth200 --scenes 200 --frames 20 --seed 0 --workers 2 --no-progress
fi
if [ ! -f "$RUN/trainer_state.pt" ]; then
    mkdir -p runs && cp -r training/nano-v2 "$RUN"
fi
exec nice -n 19 $BIN/drivemamba train --config training/nano-v2.json --data runs/synth200 --out "$RUN" \
    --epochs 6 --batch-size 2 --warmup-steps 200 --save-every 200 --seed 0 \
    --augment --denoise-groups 10 --depth-object-weight 10 --no-progress --resume
