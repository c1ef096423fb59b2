# GPU job 1: expert success on the three tasks, then the sim bundle (data -> models -> bundle -> check).
set -o pipefail
. experiments/gpu/setup.sh || exit 1
mkdir -p "$OUT/results"
timeout 150 python3 experiments/expert_success.py --episodes 64 --preset sim --results "$OUT/results" 2>&1 | grep -v warp | tee "$OUT/expert.log"
timeout 420 python3 experiments/build_sim_bundle.py --out /tmp/sim_bundle --data /tmp/sim_data --results "$OUT/results" \
  --gen-batch 256 ${BUILD_ARGS:-} 2>&1 | grep -v -e warp -e 'it/s]' | tee "$OUT/build.log"
tar -C /tmp -cf "$OUT/sim_bundle.tar" sim_bundle && ls -la "$OUT"
