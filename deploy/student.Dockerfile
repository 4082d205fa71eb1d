# syntax=docker/dockerfile:1
# The student trainer image: `sopd student train` under torchrun (one node's ranks; DDP or FSDP).
#
#   docker build -f deploy/student.Dockerfile -t sopd-student:0.1.0 .     # from the repository root
#   docker run --gpus all --shm-size 8g -v $PWD/data:/data:ro -v ckpt:/checkpoints -v hf-cache:/cache/huggingface \
#       -e SOPD_TEACHER=zenoh:tcp/10.0.0.2:7447 -e ZENOH_CONFIG=/run/secrets/zenoh_client.json5 ... sopd-student:0.1.0
#
# Configured through environment variables (below). The zenoh client config (it holds the zenoh
# password) and the teacher's bearer token are mounted secret files, never part of the image.

# PyTorch's own runtime image (pinned by tag): torch 2.8.0 for CUDA 12.8 with cuDNN 9 and NCCL. The code needs
# torch >= 2.6 (FSDP2's `fully_shard` in torch.distributed.fsdp; transformers 5 asks the same), pyproject's
# floor; tests/test_deploy_files.py checks that this tag, that floor and the code agree.
FROM pytorch/pytorch:2.8.0-cuda12.8-cudnn9-runtime

RUN useradd --uid 10001 --create-home --shell /usr/sbin/nologin sopd \
    && mkdir -p /cache/huggingface /data /checkpoints \
    && chown -R sopd:sopd /cache /data /checkpoints

WORKDIR /opt/sopd
COPY pyproject.toml README.md ./
COPY protocol ./protocol
COPY models ./models
COPY task ./task
COPY teacher_server ./teacher_server
COPY student_worker ./student_worker
COPY sopd ./sopd
RUN pip install --no-cache-dir . && python -c "import sopd.cli, student_worker.train"

ENV HF_HOME=/cache/huggingface \
    PYTHONUNBUFFERED=1 \
    TOKENIZERS_PARALLELISM=false \
    SOPD_TEACHER=zenoh:tcp/router:7447 \
    SOPD_STUDENT_MODEL=Qwen/Qwen2.5-VL-3B-Instruct \
    SOPD_DATA=/data/train.jsonl \
    SOPD_OUT=/checkpoints/sopd \
    SOPD_NNODES=1 \
    SOPD_NPROC_PER_NODE=1 \
    SOPD_NODE_RANK=0 \
    SOPD_MASTER_ADDR=127.0.0.1 \
    SOPD_MASTER_PORT=29500 \
    SOPD_TRAIN_ARGS=""

# The model cache is a volume; data and checkpoints are mounted by the orchestrator.
VOLUME ["/cache/huggingface"]
USER sopd

# One torchrun per node. torchrun forwards SIGTERM to the ranks and SIGKILLs them 30 s later (torch
# 2.8's fixed shutdown timeout): a rank finishes its step and writes a checkpoint if that fits, then
# exits 143; the --save-every checkpoints are the ones to count on. Rerun with `--resume $SOPD_OUT`
# (in SOPD_TRAIN_ARGS) to continue.
CMD ["sh", "-c", "exec torchrun --nnodes \"$SOPD_NNODES\" --nproc-per-node \"$SOPD_NPROC_PER_NODE\" --node-rank \"$SOPD_NODE_RANK\" --master-addr \"$SOPD_MASTER_ADDR\" --master-port \"$SOPD_MASTER_PORT\" -m sopd.cli student train --teacher \"$SOPD_TEACHER\" --model \"$SOPD_STUDENT_MODEL\" --data \"$SOPD_DATA\" --out \"$SOPD_OUT\" $SOPD_TRAIN_ARGS"]
