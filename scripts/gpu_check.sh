#!/usr/bin/env bash
# The GPU check of the batched env (its output belongs in docs/benchmarks.md,
# "Batched ManiSkill env"), for a machine with an NVIDIA GPU and CUDA (one short script):
#   1. installs what it needs (scripts/setup.sh --maniskill --dev: the pinned stack, ManiSkill3;
#      a machine with a GPU driver has its own Vulkan device);
#   2. measures RLlib env steps/s on PickCube-v1 with 256, 1024 and 4096 GPU sub-envs in one
#      batched simulator, penalty and curriculum on (scripts/bench_batched_env.py; the goal is
#      >= 20k steps/s on one H100);
#   3. trains PPO penalty_bidirectional on PickCube-v1 on the GPU simulator
#      (tune_configs/pickcube_ppo_gpu.yaml; the goal is >= 90 % success within 10 minutes),
#      evaluating every 1M env steps, and prints each evaluation with its wall time.
# Results go to $OUT (or ./gpu_check_out): bench.json, bench.log, train.log, mlflow.db.
#
#   bash scripts/gpu_check.sh [--skip-install] [--train-minutes N]
set -euo pipefail

repo_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
out=${OUT:-$repo_root/gpu_check_out}
install=1
train_minutes=12
while [[ $# -gt 0 ]]; do
    case "$1" in
        --skip-install) install=0 ;;
        --train-minutes) train_minutes=$2; shift ;;
        -h | --help) sed -n '2,13p' "$0"; exit 0 ;;
        *) echo "gpu_check: unknown option $1 (allowed: --skip-install, --train-minutes N)" >&2; exit 2 ;;
    esac
    shift
done
mkdir -p "$out"
log() { printf '[gpu_check] %s\n' "$*" | tee -a "$out/summary.txt" >&2; }

if ! command -v nvidia-smi >/dev/null 2>&1; then
    log "no nvidia-smi: this script is for a machine with an NVIDIA GPU"
    exit 2
fi
log "card: $(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader)"
if [[ $install -eq 1 ]]; then
    bash "$repo_root/scripts/setup.sh" --maniskill --dev
fi
py="$repo_root/.venv/bin/python"
if ! "$py" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)'; then
    log "torch in $repo_root/.venv sees no CUDA device ($("$py" -c 'import torch; print(torch.__version__)')): install a CUDA build of torch there"
    exit 2
fi
export PYTHONUNBUFFERED=1 RAY_TMPDIR=${RAY_TMPDIR:-/tmp}

log "1/2 batched throughput: 256, 1024, 4096 GPU sub-envs"
"$py" "$repo_root/scripts/bench_batched_env.py" --sim-backend gpu --num-envs 256 1024 4096 \
    --steps 40000 --rounds 2 --json "$out/bench.json" 2>&1 | tee "$out/bench.log"

log "2/2 PPO penalty_bidirectional on PickCube-v1, GPU simulator, ${train_minutes} min at most"
cd "$out"
start=$(date +%s)
set +e
timeout "$((train_minutes * 60))" "$repo_root/.venv/bin/bidirpen" train \
    --config "$repo_root/tune_configs/pickcube_ppo_gpu.yaml" \
    --tracking-uri "sqlite:///$out/mlflow.db" 2>&1 | tee "$out/train.log"
status=${PIPESTATUS[0]}
set -e
log "train exit status $status after $(( $(date +%s) - start )) s (124: stopped at the time limit)"
log "evaluations during training (from MLflow): env steps, training seconds, success"
"$py" - "$out/mlflow.db" <<'PY' 2>&1 | tee -a "$out/summary.txt"
import sys

from mlflow.tracking import MlflowClient

from bidirpen_ray import metrics

client = MlflowClient(tracking_uri=f"sqlite:///{sys.argv[1]}")
for experiment in client.search_experiments():
    for run in client.search_runs([experiment.experiment_id]):
        success = client.get_metric_history(run.info.run_id, metrics.PERIODIC_EVAL_SUCCESS_RATE)
        seconds = {
            m.step: m.value
            for m in client.get_metric_history(run.info.run_id, metrics.PERIODIC_EVAL_TRAIN_SECONDS)
        }
        for m in sorted(success, key=lambda m: m.step):
            print(f"{run.info.run_name}: {m.step} env steps, {seconds.get(m.step, float('nan')):.0f} s, success {m.value:.2f}")
PY
