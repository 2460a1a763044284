#!/bin/bash
# bidirpen_ray: a Ray cluster on this Slurm allocation running one tune / ablation job.
# Rendered by `bidirpen cluster sbatch` ({{rendered_at}}); see docs/usage/cluster.md.
#SBATCH --job-name={{job_name}}
#SBATCH --nodes={{nodes}}
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task={{cpus_per_node}}
{{gpu_directive}}#SBATCH --time={{time}}
{{partition_directive}}{{account_directive}}#SBATCH --output={{log_dir}}/%x-%j.out
#SBATCH --open-mode=append
# USR1 to this batch shell {{signal_lead_s}} s before the time limit: trials checkpoint, the job
# requeues itself (at most {{max_restarts}} times) and the next run resumes the same experiment.
#SBATCH --signal=B:USR1@{{signal_lead_s}}
#SBATCH --requeue
set -uo pipefail
umask 077  # the token, logs and results are the user's only

# --- environment (modules, virtual environment) ---
{{setup}}

shared={{shared}}
restart=${SLURM_RESTART_COUNT:-0}
max_restarts={{max_restarts}}
job_dir="$shared/jobs/$SLURM_JOB_ID"
mkdir -p "$job_dir" {{log_dir}}
export MLFLOW_TRACKING_URI={{mlflow_uri}}
record() { bidirpen cluster record --file "$shared/jobs.jsonl" --job-id "$SLURM_JOB_ID" "$@"; }
commit=$(git -C "${SLURM_SUBMIT_DIR:-.}" rev-parse HEAD 2>/dev/null || echo unknown)
record --event start --restart "$restart" --commit "$commit" --nodes "$SLURM_JOB_NODELIST" \
    --command {{command_quoted}}

# --- ports: this job's own range, so jobs sharing a node do not collide ---
export BP_PORT_BASE=$(( {{port_min}} + (SLURM_JOB_ID % {{port_slots}}) * {{port_stride}} ))
export BP_NODE_BLOCK={{node_block}} BP_NODES_PER_HOST={{nodes_per_host}} BP_GCS_PORT=$BP_PORT_BASE
export BP_DASHBOARD_PORT=$(( BP_PORT_BASE + 1 )) BP_CLIENT_PORT=$(( BP_PORT_BASE + 2 ))
export BP_BIND={{bind}} BP_DASHBOARD_BIND={{dashboard_bind}} BP_NODE_TMP={{node_tmp}}
export BP_GPUS={{gpus_per_node}}
mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
head_node=${nodes[0]}

# --- token authentication: a token of this job, readable by the user only ---
export RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH="$job_dir/ray_token"
# No Prometheus endpoint: Ray's metrics exporter listens on every interface and answers without
# the token (docs/usage/cluster.md,
# "Ports: every listener, its bind address and who may connect").
export RAY_enable_metrics_collection=0
python -c 'import secrets; print(secrets.token_hex(32))' >"$RAY_AUTH_TOKEN_PATH"
chmod 600 "$RAY_AUTH_TOKEN_PATH"

# --- one Ray node per Slurm node, each in its own step ---
cat >"$job_dir/ray_node.sh" <<'NODE'
#!/bin/bash
# ray_node.sh head|worker: start this node's Ray process (blocks until stopped).
set -euo pipefail
role=$1
# This node's index in the job's node list (SLURM_NODEID counts within the step, not the job).
mapfile -t all < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
index=0
for i in "${!all[@]}"; do [[ ${all[$i]} == "$SLURMD_NODENAME" ]] && index=$i; done
if [[ $BP_BIND == loopback ]]; then ip=127.0.0.1; else ip=$(hostname --ip-address | awk '{print $1}'); fi
# Port block: nodes of one job share a host only up to BP_NODES_PER_HOST at a time.
b=$(( BP_PORT_BASE + 10 + (index % BP_NODES_PER_HOST) * BP_NODE_BLOCK ))
tmp="$BP_NODE_TMP/bp$SLURM_JOB_ID.$index"  # short: Ray's socket paths must stay < 107 chars
trap 'rm -rf "$tmp"' EXIT
args=(--block --node-ip-address="$ip" --num-cpus="${SLURM_CPUS_PER_TASK:-1}" --num-gpus="$BP_GPUS"
    --temp-dir="$tmp" --node-manager-port=$b --object-manager-port=$(( b + 1 ))
    --dashboard-agent-listen-port=$(( b + 2 )) --dashboard-agent-grpc-port=$(( b + 3 ))
    --runtime-env-agent-port=$(( b + 5 ))
    --min-worker-port=$(( b + 10 )) --max-worker-port=$(( b + BP_NODE_BLOCK - 1 ))
    --resources="{\"bidirpen_node_$index\": 1}")
if [[ $role == head ]]; then
    if [[ $BP_DASHBOARD_BIND == loopback ]]; then dash=127.0.0.1; else dash=$ip; fi
    echo "$ip" >"$BP_JOB_DIR/head_ip"
    # The autoscaler's and the dashboard's Prometheus servers take fixed ports (44217, 44227)
    # on all interfaces and answer without the token; Ray has no switch for them, and skips
    # each one whose port cannot be bound: point both at the GCS port (docs/usage/cluster.md).
    export AUTOSCALER_METRIC_PORT=$BP_GCS_PORT DASHBOARD_METRIC_PORT=$BP_GCS_PORT
    exec ray start --head --port="$BP_GCS_PORT" --ray-client-server-port="$BP_CLIENT_PORT" \
        --dashboard-host="$dash" --dashboard-port="$BP_DASHBOARD_PORT" "${args[@]}"
fi
exec ray start --address="$BP_HEAD_ADDRESS" "${args[@]}"
NODE
export BP_JOB_DIR="$job_dir"
rm -f "$job_dir/head_ip"
srun --nodes=1 --ntasks=1 --overlap -w "$head_node" bash "$job_dir/ray_node.sh" head &
steps=($!)
for _ in $(seq 120); do [[ -s "$job_dir/head_ip" ]] && break; sleep 1; done
head_ip=$(cat "$job_dir/head_ip" 2>/dev/null || true)
export BP_HEAD_ADDRESS="$head_ip:$BP_GCS_PORT" RAY_ADDRESS="$head_ip:$BP_GCS_PORT"
if (( ${#nodes[@]} > 1 )); then
    srun --nodes=$(( ${#nodes[@]} - 1 )) --ntasks=$(( ${#nodes[@]} - 1 )) --ntasks-per-node=1 \
        --overlap --exclude="$head_node" bash "$job_dir/ray_node.sh" worker &
    steps+=($!)
fi

stop_ray() {
    kill -TERM "${steps[@]}" 2>/dev/null
    wait "${steps[@]}" 2>/dev/null
    rm -f "$RAY_AUTH_TOKEN_PATH"
}

if [[ -z $head_ip ]] || ! bidirpen cluster wait --address "$RAY_ADDRESS" --nodes ${#nodes[@]} --timeout 180; then
    echo "bidirpen: the Ray cluster did not come up (see the steps' output above)" >&2
    stop_ray
    record --event end --restart "$restart" --exit-status 1 --outcome failed
    exit 1
fi
echo "bidirpen: Ray cluster of ${#nodes[@]} nodes at $RAY_ADDRESS (dashboard ${BP_DASHBOARD_BIND} port $BP_DASHBOARD_PORT)"

# --- the experiment; USR1 / TERM are forwarded to it ---
signalled=""
forward() { signalled=$1; echo "bidirpen: $1 received, forwarding to the driver" >&2; kill -"$1" "$driver" 2>/dev/null; }
trap 'forward USR1' USR1
trap 'forward TERM' TERM
{{command}} --set tune.storage_path="$shared/ray_results" --tracking-uri "$MLFLOW_TRACKING_URI" --auto-resume &
driver=$!
while true; do
    wait "$driver"
    status=$?
    kill -0 "$driver" 2>/dev/null || break  # `wait` returns early when a trapped signal arrives
done
trap - USR1 TERM
stop_ray

if (( status == 0 )); then
    record --event end --restart "$restart" --exit-status 0 --outcome completed
elif (( status == {{preempted_exit}} )) && [[ $signalled == USR1 ]] && (( restart < max_restarts )); then
    record --event end --restart "$restart" --exit-status "$status" --outcome requeued
    scontrol requeue "$SLURM_JOB_ID"
elif (( status == {{preempted_exit}} )); then
    record --event end --restart "$restart" --exit-status "$status" --outcome stopped
else
    record --event end --restart "$restart" --exit-status "$status" --outcome failed
fi
exit "$status"
