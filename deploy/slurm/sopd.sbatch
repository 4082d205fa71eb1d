#!/bin/bash
# The sopd topology as one SLURM job: a zenoh router, one teacher replica per GPU on the teacher
# node(s) (each its own job step), then the students as `srun torchrun` across the student nodes.
#
#   sbatch deploy/slurm/sopd.sbatch                         # defaults below; override with --export or env
#   TEACHER_NODES=2 STUDENT_NODES=4 sbatch --nodes=6 deploy/slurm/sopd.sbatch
#
# Needs: sopd installed on every node (`pip install .` into the job's Python, CUDA torch first),
# a shared file system for DATA, OUT and HF_HOME, and the secrets below (files readable by you
# only: chmod 600; every step runs as you). Nothing secret is written into this script or its output.
#
# Stopping: `--signal=B:TERM@120` sends SIGTERM to this batch shell 120 s before the time limit (and
# scancel does too); the trap below passes it to the students' step first (srun -> torchrun -> ranks:
# finish the step, checkpoint), waits for them, then stops the router and the replicas. torchrun
# SIGKILLs its ranks 30 s after it forwards SIGTERM (a fixed shutdown timeout in torch 2.8; newer
# torchrun reads --shutdown-timeout / TORCH_ELASTIC_SHUTDOWN_TIMEOUT): a SIGTERM checkpoint must fit
# in those 30 s whatever the lead time, so the --save-every checkpoints are the ones to count on.
#SBATCH --job-name=sopd
#SBATCH --nodes=3
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=8
#SBATCH --time=24:00:00
#SBATCH --signal=B:TERM@120
#SBATCH --output=sopd-%j.out
set -euo pipefail

: "${TEACHER_NODES:=1}"
: "${STUDENT_NODES:=2}"
: "${GPUS_PER_NODE:=8}"
: "${TEACHER_MODEL:=Qwen/Qwen3-VL-8B-Instruct}"
: "${STUDENT_MODEL:=Qwen/Qwen2.5-VL-3B-Instruct}"
: "${DATA:=$HOME/sopd/data/train.jsonl}"
: "${OUT:=$HOME/sopd/runs/$SLURM_JOB_ID}"
: "${HF_HOME:=$HOME/.cache/huggingface}"
: "${ZENOH_PORT:=7447}"
: "${SECRETS:=$HOME/.sopd}"   # users (router), client.json5 (replicas, students), teacher_token, hf_token (optional)
: "${READY_TIMEOUT:=3600}"    # seconds for every replica to load (a first download is ~17 GB per replica)
: "${READY_POLL:=15}"         # seconds between readiness checks
: "${STOP_TIMEOUT:=90}"       # seconds the service steps get to drain after SIGTERM, then SIGKILL
export HF_HOME TOKENIZERS_PARALLELISM=false
export ZENOH_CONFIG="$SECRETS/client.json5"           # what every zenoh client (the students) reads
export SOPD_TEACHER_TOKEN_FILE="$SECRETS/teacher_token"
# huggingface_hub's token (gated or private models) from a file, never from this script
if [ -f "$SECRETS/hf_token" ]; then export HF_TOKEN_PATH="$SECRETS/hf_token"; fi

NODES=$(scontrol show hostnames "$SLURM_JOB_NODELIST")
ROUTER_HOST=$(echo "$NODES" | head -n 1)
TEACHER_HOSTS=$(echo "$NODES" | head -n "$TEACHER_NODES")
STUDENT_HOSTS=$(echo "$NODES" | tail -n +"$((TEACHER_NODES + 1))" | head -n "$STUDENT_NODES")
STUDENT_HEAD=$(echo "$STUDENT_HOSTS" | head -n 1)
ROUTER="tcp/$ROUTER_HOST:$ZENOH_PORT"
N_TEACHERS=$((TEACHER_NODES * GPUS_PER_NODE))

# The router's config with the users file of this job (deploy/zenoh/router.json5 names /run/secrets/zenoh_users).
ROUTER_CONFIG="$OUT/router.json5"
mkdir -p "$OUT"
sed "s#/run/secrets/zenoh_users#$SECRETS/users#" "$SLURM_SUBMIT_DIR/deploy/zenoh/router.json5" > "$ROUTER_CONFIG"

# Stop the service steps when the students end or fail, when the wait below gives up, or on SIGTERM
# (after the students have checkpointed): SIGTERM, STOP_TIMEOUT seconds to drain, then SIGKILL.
STUDENTS=""
SERVICES=()
cleanup() {
    kill -TERM $(jobs -pr) 2>/dev/null || true
    for _ in $(seq "$STOP_TIMEOUT"); do [ -z "$(jobs -pr)" ] && break; sleep 1; done
    kill -KILL $(jobs -pr) 2>/dev/null || true
}
on_term() {
    echo "SIGTERM: the students checkpoint first, then the services stop" >&2
    if [ -n "$STUDENTS" ]; then kill -TERM "$STUDENTS" 2>/dev/null || true; wait "$STUDENTS" || true; fi
    exit 143
}
trap cleanup EXIT
trap on_term TERM

# 1. the router: a CPU-only step on the first node, beside a teacher replica
srun --nodes=1 --ntasks=1 --nodelist="$ROUTER_HOST" --cpus-per-task=2 --gpus=0 --overlap --kill-on-bad-exit=1 \
    sopd router --listen "tcp/0.0.0.0:$ZENOH_PORT" --zenoh-config "$ROUTER_CONFIG" &
SERVICES+=("$!")

# 2. the teacher replicas: one job step per GPU (HTTP on 8000 + GPU index, for /metrics and curl)
for host in $TEACHER_HOSTS; do
    for gpu in $(seq 0 $((GPUS_PER_NODE - 1))); do
        srun --nodes=1 --ntasks=1 --nodelist="$host" --gpus=1 --cpus-per-task=8 --exact --kill-on-bad-exit=1 \
            sopd teacher serve --model "$TEACHER_MODEL" --host 0.0.0.0 --port "$((8000 + gpu))" --dtype bfloat16 \
            --zenoh-connect "$ROUTER" --zenoh-config "$SECRETS/client.json5" --replica-id "$host-gpu$gpu" \
            --teacher-token-file "$SECRETS/teacher_token" &
        SERVICES+=("$!")
    done
done

# Wait until every replica has loaded its model and announced itself (liveliness over zenoh), at
# most READY_TIMEOUT seconds, and give up at once when a service step has exited (a replica that
# cannot load its model would otherwise hold the job until its time limit).
DEADLINE=$((SECONDS + READY_TIMEOUT))
until sopd teacher info --teacher "zenoh:$ROUTER" --json --timeout 10 > "$OUT/replicas.json" 2> /dev/null \
        && python3 -c 'import json, sys; sys.exit(len(json.load(open(sys.argv[1]))) < int(sys.argv[2]))' "$OUT/replicas.json" "$N_TEACHERS"; do
    for pid in "${SERVICES[@]}"; do
        if ! kill -0 "$pid" 2> /dev/null; then
            echo "a service step (pid $pid: the router or a teacher replica) exited before all $N_TEACHERS replicas were ready" >&2
            exit 1
        fi
    done
    if [ "$SECONDS" -ge "$DEADLINE" ]; then
        echo "not all $N_TEACHERS teacher replicas were ready after ${READY_TIMEOUT}s (READY_TIMEOUT)" >&2
        exit 1
    fi
    sleep "$READY_POLL"
done
echo "$N_TEACHERS teacher replicas ready behind zenoh:$ROUTER"

# 3. the students: one torchrun per student node, 8 ranks each, rendezvous on the first student node;
#    the job's exit code is theirs. `--resume auto`: a requeued or resubmitted job continues the run
#    in $OUT/train from its last good checkpoint (the first one starts it)
srun --nodes="$STUDENT_NODES" --ntasks-per-node=1 --nodelist="$(echo $STUDENT_HOSTS | tr ' ' ,)" --gpus-per-node="$GPUS_PER_NODE" \
    --cpus-per-task=64 --kill-on-bad-exit=1 \
    torchrun --nnodes "$STUDENT_NODES" --nproc-per-node "$GPUS_PER_NODE" --rdzv-backend c10d \
    --rdzv-endpoint "$STUDENT_HEAD:29500" --rdzv-id "$SLURM_JOB_ID" \
    -m sopd.cli student train --teacher "zenoh:$ROUTER" --model "$STUDENT_MODEL" --data "$DATA" --out "$OUT/train" \
    --resume auto --save-every 200 --teacher-deadline 1800 &
STUDENTS=$!
wait "$STUDENTS"   # in the background + wait, so that SIGTERM runs on_term at once (bash defers traps during a foreground command)
