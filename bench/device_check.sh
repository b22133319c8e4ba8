#!/usr/bin/env bash
# The device check: bench/gpu_check.sh (GPU training, policy and Fast-WAM figures) and the ingest
# scale run with --workers 1/4/8/16, on a lent machine with one GPU and 16 cores whose python3 holds
# torch 2.11 but not LeRobot, PyAV, the log readers or Pinocchio, and which reaches no network.
# What it lacks (bench/device_wheels.txt, Pinocchio's modules and libraries, the labelled sample
# dataset) is installed here into one folder, stripped, xz-compressed and split into parts; a call
# carries at most 64 MiB with the working tree (~23 MiB), so one part travels per call, all calls on
# one warm machine (it stays warm 30 s after a call: make the next call at once).
#
#   bash bench/device_check.sh prepare         # here, once: .device/part1 ... partN; prints the calls
#   bash bench/device_check.sh receive .device/part1                  # there, call 1 (carry .device/part1)
#   bash bench/device_check.sh receive .device/partN && bash bench/device_check.sh run   # the last call
#   bash bench/device_check.sh dry-run         # here: every call's steps on the CPU, tiny, in a Python
#                                              # that sees only the device's packages (bench/device_packages.txt)
#
# `run` writes ingest_scale.txt and gpu_check.txt to $OUT (the device tool's folder; .device/out
# elsewhere) and ends with "device_check: ok". Expected on the device: under a minute per `receive`
# call and 6 to 8 for the last, the machine's start not counted.
set -euo pipefail
cd "$(dirname "$0")/.."
repo="$PWD"
py="${PYTHON:-python3}"
root="${DEVICE_ROOT:-/tmp/prowam-device}"  # there: the received parts, then site/ and dataset/
limit_bytes=$((64 * 1024 * 1024))

tree_bytes() { git ls-files -z | xargs -0 du -cb 2>/dev/null | tail -1 | cut -f1; }
mib() { echo "$(( $1 / 1024 / 1024 )) MiB"; }

prepare() {
  local vpy=.venv/bin/python
  [ -x "$vpy" ] || { echo "device_check: run scripts/setup.sh first (no .venv)"; exit 1; }
  rm -rf .device/wheels .device/stage .device/part*
  mkdir -p .device/wheels .device/stage/site
  local name pin pins=()
  while read -r name; do
    pin=$(grep -i -m1 -E "^${name//./\\.}==" constraints.txt) \
      || { echo "device_check: $name is not pinned in constraints.txt"; exit 1; }
    pins+=("$pin")
  done < <(grep -v -E '^\s*(#|$)' bench/device_wheels.txt)
  "$vpy" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .device/wheels "${pins[@]}" 2>/dev/null \
    || { echo "device_check: pip download failed for one of: ${pins[*]}"; exit 1; }
  "$vpy" -m pip install -q --no-index --no-deps --no-compile --target .device/stage/site .device/wheels/*.whl
  # Pinocchio: its Python modules and the shared libraries they load, and the sample world's robot
  local sp cm=cmeel.prefix
  sp=$("$vpy" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
  (
    cd "$sp"
    export LD_LIBRARY_PATH="$sp/$cm/lib"
    {
      find "$cm"/lib/python3.12/site-packages/{pinocchio,eigenpy,coal,hppfcl} \( -name "*.py" -o -name "*.so" \) \
        -not -path "*__pycache__*"
      for so in $(find "$cm/lib/python3.12/site-packages" -name "*.so"); do
        ldd "$so" | grep -o "$sp/$cm/lib/[^ ]*" | sed "s|^$sp/||"
      done
      find "$cm/share/example-robot-data/robots/panda_description" \( -name "*.urdf" -o -name "*.srdf" \)
    } | sort -u | tar -chf - -T - | tar -xf - -C "$repo/.device/stage/site"
  )
  find .device/stage/site -name "*.so*" -type f -exec strip --strip-unneeded {} +
  local ds=.device/stage/dataset
  "$vpy" -m prowam_cli ingest sample_data/mcap --mapping sample_data/mapping.toml --out "$ds" --no-progress >/dev/null
  "$vpy" -m prowam_cli label-gates "$ds" --config sample_data/labels.toml >/dev/null
  # the device has no MiniLM weights: stage 1 falls back to learned word embeddings, whose tokenizer this is
  "$vpy" -m prowam_cli label-prefix "$ds" --tokenizer words >/dev/null
  tar -C .device/stage -cf - site dataset | xz -T0 -6 > .device/stage.tar.xz
  local tree total part_bytes n sum
  tree=$(tree_bytes) total=$(stat -c %s .device/stage.tar.xz)
  part_bytes=$((limit_bytes - tree - 2 * 1024 * 1024))  # 2 MiB for the tree to grow
  split -b "$part_bytes" -d -a 1 .device/stage.tar.xz .device/stage.part.
  n=$(ls .device/stage.part.* | wc -l) sum=$(sha256sum .device/stage.tar.xz | cut -d' ' -f1)
  local i=1 f
  for f in .device/stage.part.*; do
    mkdir -p ".device/part$i"
    mv "$f" ".device/part$i/stage.part.$((i - 1))"
    printf 'parts=%s\nsha256=%s\n' "$n" "$sum" > ".device/part$i/MANIFEST"
    i=$((i + 1))
  done
  rm .device/stage.tar.xz
  echo "staged $(du -sh .device/stage/site | cut -f1) of packages and $(du -sh "$ds" | cut -f1) of dataset:" \
    "$(mib "$total") compressed, $n parts of at most $(mib "$part_bytes") beside a $(mib "$tree") working tree"
  for i in $(seq 1 "$n"); do
    local cmd="bash bench/device_check.sh receive .device/part$i"
    [ "$i" = "$n" ] && cmd="$cmd && bash bench/device_check.sh run"
    echo "call $i: carry [\".device/part$i\"], command: $cmd"
  done
}

receive() {
  local dir="$1" parts sum
  [ -f "$dir/MANIFEST" ] || { echo "device_check: $dir has no MANIFEST (run prepare here and carry it)"; exit 1; }
  parts=$(sed -n 's/^parts=//p' "$dir/MANIFEST") sum=$(sed -n 's/^sha256=//p' "$dir/MANIFEST")
  mkdir -p "$root/parts"
  cp "$dir"/stage.part.* "$root/parts/"
  local have
  have=$(ls "$root/parts" | wc -l)
  if [ "$have" -lt "$parts" ]; then
    echo "device_check: $have of $parts parts received in $root/parts"
    return 0
  fi
  [ "$(cat "$root"/parts/stage.part.* | sha256sum | cut -d' ' -f1)" = "$sum" ] \
    || { echo "device_check: the $parts parts in $root/parts do not make the prepared archive (sha256)"; exit 1; }
  rm -rf "$root/site" "$root/dataset"
  cat "$root"/parts/stage.part.* | xz -d | tar -xf - -C "$root"
  ln -sfn "$repo/cli" "$root/site/prowam_cli"  # the package-dir mapping of pyproject.toml, without a build
  echo "device_check: all $parts parts received; packages in $root/site, dataset in $root/dataset"
}

run() {
  [ -d "$root/site" ] || { echo "device_check: nothing received in $root (receive every part first)"; exit 1; }
  export PYTHONPATH="$root/site:$root/site/cmeel.prefix/lib/python3.12/site-packages:$repo${PYTHONPATH:+:$PYTHONPATH}"
  export HF_HUB_OFFLINE=1 TQDM_DISABLE=1
  local out="${OUT:-$repo/.device/out}" dev="${GPU_CHECK_DEVICE:-cuda}"
  mkdir -p "$out"
  "$py" -c "import av, pinocchio, lerobot.datasets.lerobot_dataset, rosbags, mcap, prowam_cli.main, prowam_env" \
    || { echo "device_check: an import failed in $py"; exit 1; }
  local scale=(--skip-big --episodes 16 --seconds 10 --workers 4 8 16 --datatrove-tasks 16)
  [ "$dev" = cuda ] || scale=(--skip-big --episodes 2 --seconds 2 --workers 2 --datatrove-tasks 2)
  echo "== ingest scale: ${scale[*]}"
  "$py" bench/bench_ingest_scale.py "${scale[@]}" 2> "$out/ingest_scale.log" | tee "$out/ingest_scale.txt" \
    || { tail -20 "$out/ingest_scale.log"; echo "device_check: the ingest scale run failed"; exit 1; }
  echo "== gpu_check"
  PYTHON="$py" GPU_CHECK_DEVICE="$dev" GPU_CHECK_DATASET="$root/dataset" bash bench/gpu_check.sh 2>&1 \
    | tee "$out/gpu_check.txt"
  grep -q "gpu_check: ok" "$out/gpu_check.txt" || { echo "device_check: gpu_check failed"; exit 1; }
  echo "device_check: ok"
}

dry_run() {
  # a Python that sees only the device's distributions: a fresh venv whose one .pth names a folder of
  # links to those distributions of .venv (their versions are this machine's, not the device's)
  local sim="${DEVICE_SIM:-/tmp/prowam-devsim}" base
  base=$(.venv/bin/python -c "import sys; print(sys.base_prefix)")/bin/python3
  rm -rf "$sim"
  "$base" -m venv --without-pip "$sim"
  .venv/bin/python - "$sim/device-packages" bench/device_packages.txt <<'EOF'
import re, sys
from importlib.metadata import distributions
from pathlib import Path

farm, names_file = Path(sys.argv[1]), Path(sys.argv[2])
norm = lambda s: re.sub(r"[-_.]+", "-", s).lower()  # noqa: E731
lines = [ln for ln in names_file.read_text().splitlines() if not ln.startswith("#")]
wanted = {norm(x) for ln in lines for x in ln.split()}
farm.mkdir(parents=True)
for dist in distributions():
    if norm(dist.metadata["Name"]) not in wanted:
        continue
    tops = {Path(str(f)).parts[0] for f in dist.files or [] if not str(f).startswith("..")}
    for top in tops - {"__pycache__"}:
        src = Path(dist.locate_file(top))
        if src.exists() and not (farm / top).exists():
            (farm / top).symlink_to(src)
EOF
  echo "$sim/device-packages" > "$(ls -d "$sim"/lib/python3*/site-packages)/device.pth"
  ls -d .device/part1 >/dev/null 2>&1 || prepare
  export PYTHON="$sim/bin/python" DEVICE_ROOT="$sim/root" GPU_CHECK_DEVICE=cpu
  local dir
  for dir in .device/part*; do bash "$0" receive "$dir"; done
  bash "$0" run
}

case "${1:-}" in
  prepare) prepare ;;
  receive) receive "${2:?receive needs a part folder}" ;;
  run) run ;;
  dry-run) dry_run ;;
  *) echo "usage: bash bench/device_check.sh prepare | receive DIR | run | dry-run"; exit 2 ;;
esac
