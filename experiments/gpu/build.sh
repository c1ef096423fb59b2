# One GPU job, end to end: the sim bundle (data -> models -> bundle -> first check), then the
# imagination probes and the OOD table at reduced trial counts. Each stage has its own time limit
# and results are re-packed after each stage, so a stage that runs out of time costs only itself.
set -o pipefail
. experiments/gpu/setup.sh || exit 1
R=/tmp/results; mkdir -p $R
pack() { tar -C /tmp -cf "$OUT/results.tar" results; }
stage() { local limit=$1; shift; timeout "$limit" "$@" 2>&1 | grep -v -e warp -e 'it/s]' -e 's/it]' | tee -a "$OUT/log.txt"; pack; }
stage ${T_BUILD:-330} python3 experiments/build_sim_bundle.py --out /tmp/sim_bundle --data /tmp/sim_data --results $R \
  --gen-batch 256 ${BUILD_ARGS:-}
[ -f /tmp/sim_bundle/bundle.json ] && tar -C /tmp -cf "$OUT/sim_bundle.tar" sim_bundle
rm -rf /tmp/sim_data
stage ${T_PROBE:-80} python3 experiments/imagination_quality.py --checkpoints /tmp/sim_bundle --states ${PROBE_STATES:-128} --results $R
stage ${T_TABLE:-150} python3 experiments/steering_tables.py --checkpoints /tmp/sim_bundle --tables ood_objects \
  --trials ${TRIALS:-50} --oracle-trials ${ORACLE_TRIALS:-25} --results $R
stage ${T_SIM:-40} python3 benchmarks/sim_throughput.py --batches ${SIM_BATCHES:-1024} --steps 10 --repeats 2 --results $R
ls -la "$OUT"
