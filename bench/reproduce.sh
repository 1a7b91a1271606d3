#!/usr/bin/env bash
# Regenerates every number in RESULTS.md: trains the shipped policies with the
# distributed system (zenav up) and camera-env2-dagger with zenav distill (DAgger from
# laser-env2-sector), evaluates each on both office scenarios (5 runs), draws
# the learning curves, measures depth accuracy and runs the speed benchmarks; then
# prints RESULTS.md's tables (bench/results_table.py).
#
#   bash bench/reproduce.sh            # full: about 6 hours on a 2-core CPU machine
#   bash bench/reproduce.sh --quick    # smoke run of every step (2 policies): ~10 minutes
#   OUT=somewhere bash bench/reproduce.sh [--quick]   # results folder (default results/)
#   SHIP=1 bash bench/reproduce.sh     # also copy the trained policies to actors/policies/
#
# The Env-2 policies and laser-env1 train with randomisation.random_layouts=0.75 (three episodes in
# four in a random office-like layout, actors/layouts.py): without it a policy learns its
# training world and drives into the first desk of the office scenarios
# (laser-env1-paper and camera-env1 train as in the paper, for comparison). Each is then
# evaluated on both offices and on validation routes in new layouts (--world rooms).
set -euo pipefail
cd "$(dirname "$0")/.."

QUICK=0
[[ "${1:-}" == "--quick" ]] && QUICK=1
OUT=${OUT:-results}
ZENAV=${ZENAV:-zenav}
PY=${PY:-python}
mkdir -p "$OUT"

if (( QUICK )); then
  SCALE=0 RUNS=1 VAL_RUNS=1 FRAMES=20 BENCH=0
else
  SCALE=1 RUNS=5 VAL_RUNS=6 FRAMES=400 BENCH=1
fi
steps() { if (( SCALE )); then echo "$1"; else echo 1500; fi; }
RANDOM_LAYOUTS="--set randomisation.random_layouts=0.75"

# name | world | obs | algo | env steps | extra zenav up arguments | init | select.
# The steps are those of the shipped policies (camera-env2 was stopped at 113,850 steps
# by the time budget). init: start from that earlier run's checkpoint (networks,
# optimisers, replay buffer: transfer from laser to camera): the one its selection
# picked, else its newest. select: ship the checkpoint that does best on 16 validation
# routes in new random layouts (bench/select_checkpoint.py), not the last.
# camera-env2-sector is made in three legs, as shipped: ray-cast ranges with 5 columns per
# beam, then with 15, then the depth network in the loop.
SECTOR="--set laser.rays_per_beam=5 --set reward.c_r=100 --set sac.gamma=0.995"
CAMERA_MEMORY="--set camera.memory_s=4"
DAGGER_SET="--set randomisation.random_layouts=0.75 --set camera.memory_s=8"
RAYCAST="--set camera.depth_backend=raycast --set laser.noise_std_m=0.03"
POLICIES=(
  "laser-env2|env2|laser|sac|$(steps 250000)|$RANDOM_LAYOUTS"
  "camera-env2|env2|camera|sac|$(steps 113850)|$RANDOM_LAYOUTS"
  "laser-env2-sector|env2|laser|sac|$(steps 400000)|$RANDOM_LAYOUTS $SECTOR"
  "camera-env2-raycast5|env2|camera|sac|$(steps 250000)|$RANDOM_LAYOUTS $SECTOR $CAMERA_MEMORY $RAYCAST --set camera.columns_per_beam=5 --set learner.keep_checkpoints=40 --set learner.checkpoint_every_s=45|laser-env2-sector|select"
  "camera-env2-raycast15|env2|camera|sac|$(steps 100000)|$RANDOM_LAYOUTS $SECTOR $CAMERA_MEMORY $RAYCAST --set camera.columns_per_beam=15 --set learner.keep_checkpoints=40 --set learner.checkpoint_every_s=45|camera-env2-raycast5|select"
  "camera-env2-sector|env2|camera|sac|$(steps 20000)|$RANDOM_LAYOUTS $SECTOR $CAMERA_MEMORY --set camera.columns_per_beam=15|camera-env2-raycast15|"
  "laser-env2-ddpg|env2|laser|ddpg|$(steps 100000)|$RANDOM_LAYOUTS --set ddpg.hidden=[256,256]"
  "laser-env1|env1|laser|sac|$(steps 60000)|$RANDOM_LAYOUTS"
  "laser-env1-sector|env1|laser|sac|$(steps 250000)|$RANDOM_LAYOUTS $SECTOR --set learner.keep_checkpoints=40 --set learner.checkpoint_every_s=60||select"
  "laser-env1-paper|env1|laser|sac|$(steps 60000)|"
  "camera-env1|env1|camera|sac|$(steps 30000)|"
)

# --quick: the two main policies only (laser and camera), for a smoke run of each step
(( QUICK )) && POLICIES=("${POLICIES[@]:0:2}")

# evaluate RUN OBS NAME: both offices, eval2-long and validation routes; ship if SHIP=1
evaluate() {
  local run=$1 obs=$2 name=$3 scenario runs
  for scenario in eval1 eval2 eval2-long rooms; do
    runs=$RUNS
    [[ $scenario == rooms ]] && runs=$VAL_RUNS
    $ZENAV eval --policy "$run/policy.npz" --obs "$obs" --world "$scenario" --runs "$runs" \
      --json "$run/eval-$scenario.json" --plot "$run/eval-$scenario.png"
  done
  if [[ "${SHIP:-0}" == 1 ]]; then
    $PY bench/ship_policy.py "$run" "$name"
  fi
}

for spec in "${POLICIES[@]}"; do
  IFS='|' read -r name world obs algo steps extra init select <<<"$spec"
  run="$OUT/$name"
  rm -rf "$run"
  cmd="zenav up --world $world --obs $obs --algo $algo --steps $steps $extra"
  start=""
  if [[ -n "${init:-}" ]]; then
    mkdir -p "$run/checkpoints"
    if [[ -f "$OUT/$init/selection.json" ]]; then
      start=$($PY -c 'import json, sys; print(json.load(open(sys.argv[1]))["best"])' \
        "$OUT/$init/selection.json")
    else
      # shellcheck disable=SC2012  # checkpoint names sort by update count
      start=$(ls "$OUT/$init"/checkpoints/ckpt-*.pt | tail -1)
    fi
    cp "$start" "$run/checkpoints/"
    cmd="$cmd  (run folder seeded with $init's checkpoint $(basename "$start"))"
  fi
  echo "== $name: $cmd"
  # shellcheck disable=SC2086  # $extra holds several arguments
  $ZENAV up --world "$world" --obs "$obs" --algo "$algo" --steps "$steps" $extra \
    --set "run.name=$name" --run-dir "$run" --quiet
  echo "$cmd" > "$run/command.txt"
  $ZENAV plot "$run" --out "$run/curve.png"
  if [[ -n "${select:-}" ]]; then
    mv "$run/policy.npz" "$run/policy-last.npz"
    # the run's own checkpoints, not the one it started from
    ckpts=()
    for c in "$run"/checkpoints/ckpt-*.pt; do
      [[ -n $start && $(basename "$c") == "$(basename "$start")" ]] || ckpts+=("$c")
    done
    $PY bench/select_checkpoint.py "${ckpts[@]}" --runs 16 --jobs 2 \
      --eval-arg=--depth --eval-arg=raycast \
      --json "$run/selection.json" --export "$run/policy.npz"
  fi
  evaluate "$run" "$obs" "$name"
done

# camera-env2-dagger: camera-env2-sector taught by laser-env2-sector (zenav distill, DAgger),
# the round shipped picked like leg 3's checkpoints, on validation routes built like the
# offices. --quick: laser-env2 into camera-env2, one short round.
if (( QUICK )); then
  TEACHER=laser-env2 STUDENT=camera-env2 DAGGER="--iterations 1 --steps 300" PICK="--runs 1"
else
  TEACHER=laser-env2-sector STUDENT=camera-env2-sector DAGGER="--iterations 8 --steps 8000"
  PICK="--runs 4 --top 3 --more-runs 8"
fi
run="$OUT/camera-env2-dagger"
rm -rf "$run"
cmd="zenav distill --teacher $TEACHER --student $STUDENT --world env2 $DAGGER_SET $DAGGER"
echo "== camera-env2-dagger: $cmd"
# shellcheck disable=SC2086  # $DAGGER_SET and $DAGGER hold several arguments
$ZENAV distill --teacher "$OUT/$TEACHER/policy.npz" --student "$OUT/$STUDENT/policy.npz" \
  --world env2 $DAGGER_SET $DAGGER --out "$run"
echo "$cmd, then python bench/select_checkpoint.py ROUNDS --world offices $PICK" > "$run/command.txt"
cp "$run/distill.png" "$run/curve.png"
mv "$run/policy.npz" "$run/policy-last.npz"
# shellcheck disable=SC2086  # $PICK holds several arguments
$PY bench/select_checkpoint.py "$run"/round-*.npz --world offices $PICK --jobs 2 \
  --json "$run/selection.json" --export "$run/policy.npz"
evaluate "$run" camera camera-env2-dagger

echo "== depth accuracy"
$ZENAV depth-eval --frames "$FRAMES" --json "$OUT/depth-eval.json" --plot "$OUT/depth-eval.png" \
  --no-progress

if (( BENCH )); then
  for b in learner_speed env_speed transport depth_service_speed; do
    echo "== bench/$b.py"
    $PY "bench/$b.py" | tail -1 > "$OUT/bench-$b.json"
  done
fi

$PY bench/results_table.py "$OUT" | tee "$OUT/tables.md"
