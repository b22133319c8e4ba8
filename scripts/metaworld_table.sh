#!/usr/bin/env bash
# Meta-World v3 from recorded logs to a closed-loop table, from one command:
#   bash scripts/metaworld_table.sh [ROWS]        (default rows: prowam,joint,act)
# 1. record 50 successful demonstrations of each task in TASKS (default pick-place-v3 shelf-place-v3
#    push-v3; reset seeds from 0) with Meta-World's scripted expert in LeRobot's MetaworldEnv
#    (scripts/record_metaworld.py, one MCAP log per episode) into runs/metaworld/logs/TASK;
# 2. ingest every task's logs into one multi-task dataset (configs/metaworld/mapping.toml: frames at
#    128 x 128, the task description as the instruction), gate labels (configs/metaworld/labels.toml:
#    windows of 10 frames at 80 Hz) and prefix targets;
# 3. stage 1 (SS-DTPE, the CPU default) into runs/metaworld/progress, and its evidence checks
#    (runs/metaworld/progress_eval.txt);
# 4. scripts/closed_loop_table.py: every row of ROWS trained at the same budget (3000 x 32 samples,
#    configs/metaworld/wam_anchors.toml for the ProWAM rows) on stage 1's training episodes, one model
#    for all tasks, rolled out in each task's env over LeRobot's MetaworldEnv on 20 reset seeds from
#    1000 (none used for a demonstration), frames resized as the dataset's were; each finished row's
#    record is copied to docs/results/metaworld/ and rows recorded there are not run again.
# Every step is skipped when its output is there (the recorder and the table resume themselves), so
# rerunning the command after an interruption goes on where it stopped. Hours on 2 cores: 11 to 22
# minutes of recording per task on one core, 33 to 42 minutes a ProWAM row, 9 to 26 minutes of
# evaluation per task and row; ACT took 62 to 68 minutes of training at this budget on the sample.
set -euo pipefail
cd "$(dirname "$0")/.."
rows="${1:-prowam,joint,act}"
tasks="${TASKS:-pick-place-v3 shelf-place-v3 push-v3}"
episodes="${EPISODES:-20}"
py=".venv/bin/python"
prowam=".venv/bin/prowam"
[ -x "$prowam" ] || { echo "metaworld_table: run 'bash scripts/setup.sh' first" >&2; exit 1; }
export MUJOCO_GL="${MUJOCO_GL:-egl}"
root="runs/metaworld"
logs=()
envs=()
for task in $tasks; do
  "$py" scripts/record_metaworld.py --task "$task" --episodes 50 --seed 0 --out "$root/logs/$task"
  logs+=("$root/logs/$task")
  envs+=(--env "prowam_env.metaworld:prowam/Metaworld-$task")
done
if [ ! -f "$root/labeled" ]; then
  "$prowam" ingest "${logs[@]}" --mapping configs/metaworld/mapping.toml --out "$root/dataset" \
    --repo-id local/prowam_metaworld --overwrite --workers 2
  "$prowam" label-gates "$root/dataset" --config configs/metaworld/labels.toml --plots "$root/gate_plots"
  "$prowam" label-prefix "$root/dataset"
  touch "$root/labeled"
fi
if [ ! -e "$root/progress/done" ]; then
  resume=()
  [ -e "$root/progress/checkpoints/last" ] && resume=(--resume)
  "$prowam" train "$root/dataset" --stage progress --out "$root/progress" "${resume[@]}"
  touch "$root/progress/done"
fi
[ -f "$root/progress_eval.txt" ] || \
  "$prowam" eval "$root/progress" "$root/dataset" --stage progress | tee "$root/progress_eval.txt"
# rows recorded in the repository (docs/results/metaworld/ROW/, a few kB each) count as finished
mkdir -p "$root/table"
for rec in docs/results/metaworld/*/; do
  if [ -d "$rec" ] && [ ! -e "$root/table/$(basename "$rec")" ]; then cp -r "$rec" "$root/table/"; fi
done
"$py" scripts/closed_loop_table.py "$root/dataset" --progress "$root/progress" --out "$root/table" \
  --wam-config configs/metaworld/wam_anchors.toml "${envs[@]}" --env-kwargs '{"image_size": 128}' \
  --episodes "$episodes" --seed 1000 --rows "$rows" --records docs/results/metaworld
