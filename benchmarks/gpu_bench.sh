# The speed benchmarks on one GPU, in about 570 s of wall time including compiles (each stage is cut
# at its limit; on a fresh machine the compiles alone may not leave time for everything: then the
# results files say what was measured and bench_log.txt where it stopped).
#
#   . experiments/gpu/setup.sh && bash benchmarks/gpu_bench.sh "$OUT/results"
#
# Writes into the results dir given as $1 (default /tmp/results): sim_throughput.json/.md (physics+render
# and physics control steps/s at 1024 and 4096 envs, first because it is the shortest), steer_latency.json/.md (paper
# preset, 1 and 2 views), latency.json/.md (sim preset stages + closed loop), wm_train_throughput.json/.md,
# value_train_cost.json/.md (a critic step: the update against the making of its pairs, sim preset),
# and bench_log.txt (everything printed). Each stage runs under `timeout`; a stage cut short keeps the
# results it wrote so far (both steer_latency and latency rewrite their file after every measurement).
# Knobs (environment): T_SIM T_STEER T_LATENCY T_TRAIN T_VALUE (s), SIM_BATCHES, STEER_VIEWS, STEER_CALLS, STEER_VARIANTS,
# LAT_ENVS, LAT_EPISODE_LENGTH, TRAIN_BATCH, EXTRA_STEER / EXTRA_LATENCY / EXTRA_TRAIN / EXTRA_VALUE (more flags),
# SIM_PRESET / STEER_PRESET / LAT_PRESET / TRAIN_PRESET / VALUE_PRESET (smoke test on CPU: all "tiny", SIM_BATCHES=2).
set -o pipefail
R=${1:-/tmp/results}
mkdir -p "$R"
LOG="$R/bench_log.txt"
: > "$LOG"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
T0=$(date +%s)
say() { echo "[gpu_bench +$(( $(date +%s) - T0 ))s] $*" | tee -a "$LOG"; }
stage() {  # stage NAME LIMIT_S CMD...
  local name=$1 limit=$2; shift 2
  say "start $name (limit ${limit}s): $*"
  timeout --kill-after=10 "$limit" "$@" 2>&1 | grep --line-buffered -v -e 'Failed to import warp' -e 'mujoco_warp' | tee -a "$LOG"
  local rc=${PIPESTATUS[0]}
  [ "$rc" = 124 ] && say "$name: TIMED OUT after ${limit}s (partial results kept)" || say "$name: exit $rc"
}
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" 2>&1 | tee -a "$LOG"
python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())" 2>&1 | tail -1 | tee -a "$LOG"

stage sim_throughput "${T_SIM:-150}" python3 benchmarks/sim_throughput.py --preset "${SIM_PRESET:-sim}" \
  --variants physics+render physics --batches ${SIM_BATCHES:-1024 4096} --steps 10 --repeats 2 --results "$R"
stage steer_latency "${T_STEER:-260}" python3 benchmarks/steer_latency.py --preset "${STEER_PRESET:-paper}" \
  --views ${STEER_VIEWS:-1 2} --calls "${STEER_CALLS:-30}" --variants ${STEER_VARIANTS:-cached sequential torch recompute} \
  --results "$R" ${EXTRA_STEER:-}
stage latency "${T_LATENCY:-90}" python3 experiments/latency.py --preset "${LAT_PRESET:-sim}" --envs ${LAT_ENVS:-64 256 1024} \
  --episode-length "${LAT_EPISODE_LENGTH:-20}" --results "$R" ${EXTRA_LATENCY:-}
stage wm_train_throughput "${T_TRAIN:-70}" python3 benchmarks/wm_train_throughput.py --preset "${TRAIN_PRESET:-paper}" \
  --batch "${TRAIN_BATCH:-2}" --results "$R" ${EXTRA_TRAIN:-}
stage value_train_cost "${T_VALUE:-90}" python3 benchmarks/value_train_cost.py --preset "${VALUE_PRESET:-sim}" \
  --results "$R" ${EXTRA_VALUE:-}
say "done; files in $R:"
ls -la "$R" | tee -a "$LOG"
