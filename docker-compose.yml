# The sopd topology on one GPU host: a zenoh router, two teacher replicas (one GPU each) and one
# student trainer (torchrun on its own GPU), talking over zenoh with user/password auth.
#
#   docker compose build                     # images from deploy/*.Dockerfile (nothing of ours is pulled)
#   docker compose up                        # needs ./secrets/ (deploy/README.md says how to make it) and ./data/
#
# Configuration: environment variables with the defaults shown (${NAME:-default}), e.g.
#   SOPD_TEACHER_MODEL=/models/my-teacher SOPD_STUDENT_GPUS=2 docker compose up
# Secrets come from ./secrets/ as compose secrets (mounted under /run/secrets/), never from an image.
name: sopd

x-teacher: &teacher
  image: sopd-teacher:${SOPD_VERSION:-0.1.0}
  build: { context: ., dockerfile: deploy/teacher.Dockerfile }
  init: true
  restart: unless-stopped
  depends_on: [router]
  environment:
    SOPD_TEACHER_TOKEN_FILE: /run/secrets/teacher_token   # HTTP needs this bearer token
  secrets:
    - teacher_token
    - source: zenoh_client
      target: zenoh_client.json5                         # zenoh reads a config by its extension
  volumes:
    - models:/cache/huggingface
    - ${SOPD_LOCAL_MODELS:-./models}:/models:ro
  shm_size: 2gb
  stop_grace_period: 60s                                 # SIGTERM drains the queue before exit
  healthcheck:   # healthy = model loaded (/readyz), so the student starts when the replicas can score
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
    interval: 15s
    start_period: 900s

services:
  router:
    image: sopd-teacher:${SOPD_VERSION:-0.1.0}
    build: { context: ., dockerfile: deploy/teacher.Dockerfile }
    init: true
    restart: unless-stopped
    command: ["sopd", "router", "--listen", "tcp/0.0.0.0:7447", "--config", "/etc/sopd/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/sopd/router.json5:ro
    secrets: [zenoh_users]
    ports: ["${SOPD_ROUTER_PORT:-7447}:7447"]
    healthcheck:   # the image's own check is for the teacher's HTTP port; a router has none
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2)"]
      interval: 10s

  teacher-0:
    <<: *teacher
    command: ["sopd", "teacher", "serve", "--model", "${SOPD_TEACHER_MODEL:-Qwen/Qwen3-VL-8B-Instruct}",
              "--host", "0.0.0.0", "--port", "8000", "--dtype", "bfloat16", "--max-batch-tokens", "${SOPD_MAX_BATCH_TOKENS:-16384}",
              "--zenoh-connect", "tcp/router:7447", "--zenoh-config", "/run/secrets/zenoh_client.json5", "--replica-id", "teacher-0"]
    ports: ["127.0.0.1:8000:8000"]
    deploy:
      resources:
        reservations:
          devices: [{ driver: nvidia, device_ids: ["${SOPD_TEACHER0_GPU:-0}"], capabilities: [gpu] }]

  teacher-1:
    <<: *teacher
    command: ["sopd", "teacher", "serve", "--model", "${SOPD_TEACHER_MODEL:-Qwen/Qwen3-VL-8B-Instruct}",
              "--host", "0.0.0.0", "--port", "8000", "--dtype", "bfloat16", "--max-batch-tokens", "${SOPD_MAX_BATCH_TOKENS:-16384}",
              "--zenoh-connect", "tcp/router:7447", "--zenoh-config", "/run/secrets/zenoh_client.json5", "--replica-id", "teacher-1"]
    ports: ["127.0.0.1:8001:8000"]
    deploy:
      resources:
        reservations:
          devices: [{ driver: nvidia, device_ids: ["${SOPD_TEACHER1_GPU:-1}"], capabilities: [gpu] }]

  student:
    image: sopd-student:${SOPD_VERSION:-0.1.0}
    build: { context: ., dockerfile: deploy/student.Dockerfile }
    init: true
    depends_on:
      teacher-0: { condition: service_healthy }
      teacher-1: { condition: service_healthy }
    # The trainer waits (retrying) until a replica has loaded its model and announced itself.
    command: ["torchrun", "--standalone", "--nproc-per-node", "${SOPD_STUDENT_GPUS:-1}",
              "-m", "sopd.cli", "student", "train", "--teacher", "zenoh:tcp/router:7447",
              "--model", "${SOPD_STUDENT_MODEL:-Qwen/Qwen2.5-VL-3B-Instruct}", "--data", "/data/${SOPD_DATA:-train.jsonl}",
              "--out", "/checkpoints/${SOPD_RUN:-sopd}", "--method", "${SOPD_METHOD:-sopd}", "--save-every", "${SOPD_SAVE_EVERY:-200}",
              "--teacher-deadline", "1800"]
    environment:
      ZENOH_CONFIG: /run/secrets/zenoh_client.json5
      SOPD_TEACHER_TOKEN_FILE: /run/secrets/teacher_token   # for http:// teacher addresses
    secrets:
      - teacher_token
      - source: zenoh_client
        target: zenoh_client.json5
    volumes:
      - models:/cache/huggingface
      - ${SOPD_LOCAL_MODELS:-./models}:/models:ro
      - ${SOPD_DATA_DIR:-./data}:/data:ro
      - checkpoints:/checkpoints
    shm_size: 8gb                                         # torch DataLoader / NCCL shared memory
    stop_grace_period: 120s                               # SIGTERM: finish the step, write a checkpoint
    deploy:
      resources:
        reservations:
          devices: [{ driver: nvidia, device_ids: ["${SOPD_STUDENT_GPU:-2}"], capabilities: [gpu] }]

volumes:
  models: {}        # the Hugging Face cache (HF_HOME): weights downloaded once, shared by the services
  checkpoints: {}   # the trainer's --out

secrets:
  teacher_token: { file: ./secrets/teacher_token }
  zenoh_users: { file: ./secrets/zenoh_users }
  zenoh_client: { file: ./secrets/zenoh_client.json5 }
