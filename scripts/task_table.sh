#!/usr/bin/env bash
# The component ablation of a multi-step task, closed loop, from one command:
#   bash scripts/task_table.sh roundtrip|stack [ROWS]
# 1. generate 40 episodes of the task (sample_data/generate.py --task, seed 0, MCAP only) into
#    runs/TASK/logs, ingest them with the sample's mapping and label them with the sample's labels
#    config (gate targets with D_pre = D_post = 20, prefix targets);
# 2. stage 1 (SS-DTPE, configs/progress_multi_step.toml: the CPU preset at three times the sample's
#    steps, for episodes three times as long) into runs/TASK/progress, its evidence checks (prowam eval
#    --stage progress: obs-frozen, act-mean) and the stage probe (scripts/progress_probe.py on the
#    generator's ground-truth stages: Z_t against t / mean training length and r_t) into runs/TASK/probe;
# 3. scripts/closed_loop_table.py: every row of ROWS trained at the same budget (3000 x 32 samples,
#    configs/wam_multi_step.toml for the ProWAM rows) on stage 1's training episodes and rolled out on
#    30 unseen scenes (reset seeds 1000..1029) of the task's env, into runs/TASK/table; each finished
#    row's record (a few kB) is copied to docs/results/TASK/, and rows recorded there are not run again;
#    then the ProWAM rows are rolled out once more with the gripper hold of 20 ticks (--gripper-min-hold
#    20: half the shortest gripper state of the demonstrations), into closed_loop_*_hold20.json.
# Every step is skipped when its output is there, and the table resumes its rows, so rerunning the
# command after an interruption goes on where it stopped. Hours on 2 cores: steps 1 and 2 take tens of
# minutes (the probe's cross-validation alone several), then 25 to 45 minutes a row.
set -euo pipefail
cd "$(dirname "$0")/.."
task="${1:?usage: bash scripts/task_table.sh roundtrip|stack [ROWS]}"
rows="${2:-prowam,joint,no_hpim,hpim_only,time_only,act,diffusion}"
case "$task" in
  roundtrip) env_id="prowam/RoundTrip-v0" ;;
  stack) env_id="prowam/Stack-v0" ;;
  *) echo "task_table: unknown task '$task' (roundtrip or stack)" >&2; exit 2 ;;
esac
py=".venv/bin/python"
prowam=".venv/bin/prowam"
[ -x "$prowam" ] || { echo "task_table: run 'bash scripts/setup.sh' first" >&2; exit 1; }
root="runs/$task"
if [ ! -f "$root/logs/ground_truth.json" ]; then
  "$py" sample_data/generate.py --task "$task" --episodes 40 --seed 0 --out "$root/logs" --formats mcap
fi
if [ ! -f "$root/labeled" ]; then
  "$prowam" ingest "$root/logs/mcap" --mapping sample_data/mapping.toml --out "$root/dataset" \
    --repo-id "local/prowam_$task" --overwrite
  "$prowam" label-gates "$root/dataset" --config sample_data/labels.toml
  "$prowam" label-prefix "$root/dataset"
  touch "$root/labeled"
fi
if [ ! -e "$root/progress/done" ]; then
  resume=()
  [ -e "$root/progress/checkpoints/last" ] && resume=(--resume)
  "$prowam" train "$root/dataset" --stage progress --out "$root/progress" \
    --config configs/progress_multi_step.toml "${resume[@]}"
  touch "$root/progress/done"
fi
"$prowam" eval "$root/progress" "$root/dataset" --stage progress | tee "$root/progress_eval.txt"
if [ ! -f "$root/probe/probe.json" ]; then
  # the probe's "mamba" run is stage 1 itself (same config, seed and split: the same weights),
  # so it is copied rather than trained again
  [ -d "$root/probe/mamba" ] || { mkdir -p "$root/probe" && cp -r "$root/progress" "$root/probe/mamba"; }
  "$py" scripts/progress_probe.py "$root/dataset" --ground-truth "$root/logs/ground_truth.json" \
    --only mamba --out "$root/probe"
fi
# rows recorded in the repository (docs/results/TASK/ROW/, a few kB each) count as finished
mkdir -p "$root/table"
for rec in docs/results/"$task"/*/; do
  if [ -d "$rec" ] && [ ! -e "$root/table/$(basename "$rec")" ]; then cp -r "$rec" "$root/table/"; fi
done
for hold in 0 20; do
  "$py" scripts/closed_loop_table.py "$root/dataset" --progress "$root/progress" --out "$root/table" \
    --wam-config configs/wam_multi_step.toml --env "$env_id" --episodes 30 --seed 1000 \
    --rows "$rows" --records "docs/results/$task" --gripper-min-hold "$hold"
done
