#!/usr/bin/env bash
# The main job end to end on the committed sample data (nothing to invent):
# ingest the MCAP sample into runs/sample/dataset, label it (interaction-anchor gate
# targets, instruction-prefix targets), then show what was written.
# Then stage 1: train the SS-DTPE progress encoder (CPU preset, about 3 minutes) and
# evaluate it on the held-out episodes. Stage 2 (the WAM) joins here when it is built.
set -euo pipefail
cd "$(dirname "$0")/.."
prowam=".venv/bin/prowam"
[ -x "$prowam" ] || { echo "quickstart: run 'bash scripts/setup.sh' first" >&2; exit 1; }
out="runs/sample/dataset"
"$prowam" ingest sample_data/mcap --mapping sample_data/mapping.toml --out "$out" --repo-id local/prowam_sample --overwrite
"$prowam" label-gates "$out" --config sample_data/labels.toml --plots runs/sample/gate_plots
"$prowam" label-prefix "$out"
"$prowam" inspect "$out"
rm -rf runs/sample/progress
"$prowam" train "$out" --stage progress --out runs/sample/progress
"$prowam" eval runs/sample/progress "$out" --stage progress
