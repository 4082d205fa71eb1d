# syntax=docker/dockerfile:1
# The teacher replica image: `sopd teacher serve` on one GPU (also runs `sopd router`).
#
#   docker build -f deploy/teacher.Dockerfile -t sopd-teacher:0.1.0 .     # from the repository root
#   docker run --gpus '"device=0"' -p 8000:8000 -v hf-cache:/cache/huggingface \
#       -e SOPD_TEACHER_TOKEN_FILE=/run/secrets/teacher_token -v $PWD/secrets/teacher_token:/run/secrets/teacher_token:ro \
#       sopd-teacher:0.1.0
#
# Configured through environment variables (below); the bearer token and the zenoh password come
# from mounted secret files at run time, never from the image.

# PyTorch's own runtime image (pinned by tag): torch 2.8.0 for CUDA 12.8 with cuDNN 9. The code needs
# torch >= 2.6 (FSDP2's `fully_shard` in torch.distributed.fsdp; transformers 5 asks the same), pyproject's
# floor; tests/test_deploy_files.py checks that this tag, that floor and the code agree.
FROM pytorch/pytorch:2.8.0-cuda12.8-cudnn9-runtime

# An unprivileged user with a fixed uid, so mounted volumes and Kubernetes' runAsUser agree.
RUN useradd --uid 10001 --create-home --shell /usr/sbin/nologin sopd \
    && mkdir -p /cache/huggingface /models \
    && chown -R sopd:sopd /cache /models

WORKDIR /opt/sopd
COPY pyproject.toml README.md ./
COPY protocol ./protocol
COPY models ./models
COPY task ./task
COPY teacher_server ./teacher_server
COPY student_worker ./student_worker
COPY sopd ./sopd
# torch is already in the base image and satisfies the project's range, so pip keeps it.
RUN pip install --no-cache-dir . && python -c "import sopd.cli, teacher_server.serve"

ENV HF_HOME=/cache/huggingface \
    PYTHONUNBUFFERED=1 \
    TOKENIZERS_PARALLELISM=false \
    SOPD_TEACHER_MODEL=Qwen/Qwen3-VL-8B-Instruct \
    SOPD_PORT=8000 \
    SOPD_DTYPE=bfloat16 \
    SOPD_MAX_BATCH_TOKENS=16384 \
    SOPD_TEACHER_ARGS=""

# The model cache (downloaded weights, ~17 GB for Qwen3-VL-8B): a volume, so a restarted or
# rescheduled replica does not download again.
VOLUME ["/cache/huggingface"]
USER sopd
EXPOSE 8000

# /healthz answers as soon as the socket is bound (before the model loads); readiness is /readyz.
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('SOPD_PORT', '8000'), timeout=4)"]

# sh -c only to expand the variables; exec makes `sopd` PID 1's replacement, so SIGTERM reaches it
# (it drains its queue, then exits 0). SOPD_TEACHER_ARGS adds flags, e.g. --zenoh-connect tcp/router:7447.
CMD ["sh", "-c", "exec sopd teacher serve --model \"$SOPD_TEACHER_MODEL\" --host 0.0.0.0 --port \"$SOPD_PORT\" --dtype \"$SOPD_DTYPE\" --max-batch-tokens \"$SOPD_MAX_BATCH_TOKENS\" $SOPD_TEACHER_ARGS"]
