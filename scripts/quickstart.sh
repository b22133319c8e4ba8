#!/usr/bin/env bash
# The main job end to end on the committed sample data (nothing to invent), on 2 CPU cores
# in the time the README states:
#   ingest the MCAP sample into runs/sample/dataset, label it (interaction-anchor gate
#   targets, instruction-prefix targets) and show what was written;
#   stage 1: train the SS-DTPE progress encoder (CPU preset) and evaluate it;
#   stage 2: fit the frozen autoencoder latent on the training frames, train the joint WAM
#   with HPIM on the frozen SS-DTPE (CPU preset plus configs/wam_anchors.toml: the anchor
#   head and end-effector chunks), evaluate it offline on the held-out
#   episodes and closed loop for 20 episodes in the sample task's gymnasium env (scenes
#   from reset seeds 1000..1019, none of them in the training set);
#   print one table of the figures.
set -euo pipefail
cd "$(dirname "$0")/.."
prowam=".venv/bin/prowam"
[ -x "$prowam" ] || { echo "quickstart: run 'bash scripts/setup.sh' first" >&2; exit 1; }
out="runs/sample/dataset"
"$prowam" ingest sample_data/mcap --mapping sample_data/mapping.toml --out "$out" --repo-id local/prowam_sample --overwrite
"$prowam" label-gates "$out" --config sample_data/labels.toml --plots runs/sample/gate_plots
"$prowam" label-prefix "$out"
"$prowam" inspect "$out"
rm -rf runs/sample/progress runs/sample/wam
"$prowam" train "$out" --stage progress --out runs/sample/progress
"$prowam" eval runs/sample/progress "$out" --stage progress
"$prowam" train "$out" --stage wam --progress runs/sample/progress --out runs/sample/wam --config configs/wam_anchors.toml
"$prowam" eval runs/sample/wam "$out" --stage wam
"$prowam" eval runs/sample/wam --env prowam/PickPlace-v0 --episodes 20 --seed 1000 --video runs/sample/rollout.mp4
.venv/bin/python scripts/summarize_run.py runs/sample
