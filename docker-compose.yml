# The sopd topology on one GPU host: a zenoh router, two teacher replicas (one GPU each) and one
# student trainer (torchrun on its own GPUs), talking over zenoh with user/password auth.
#
#   docker compose build                     # images from deploy/*.Dockerfile (nothing of ours is pulled)
#   docker compose up                        # needs ./secrets/ (deploy/README.md says how to make it) and ./data/
#
# Configuration: environment variables with the defaults shown (${NAME:-default}), e.g.
#   SOPD_TEACHER_MODEL=/models/my-teacher SOPD_STUDENT_GPUS=2,3 docker compose up
# Secrets come from ./secrets/ as compose secrets (mounted under /run/secrets/), never from an image.
# Compose bind-mounts a file secret with the host file's owner and mode (the long form's uid, gid
# and mode are honoured by swarm only), so the files must be readable by the containers' uid
# 10001: deploy/README.md makes them 0644 inside a 0700 folder that keeps other host users out.
name: sopd

x-teacher: &teacher
  image: sopd-teacher:${SOPD_VERSION:-0.1.0}
  build: { context: ., dockerfile: deploy/teacher.Dockerfile }
  init: true
  restart: unless-stopped
  depends_on: [router]
  environment:
    SOPD_TEACHER_TOKEN_FILE: /run/secrets/teacher_token   # HTTP needs this bearer token
    HF_TOKEN_PATH: /run/secrets/hf_token                  # huggingface_hub reads its token here (empty file = anonymous)
  secrets:
    - teacher_token
    - hf_token
    - source: zenoh_client
      target: zenoh_client.json5                         # zenoh reads a config by its extension
  volumes:
    - models:/cache/huggingface
    - ${SOPD_LOCAL_MODELS:-./weights}:/models:ro         # local weights; ./models is the Python package
  shm_size: 2gb
  stop_grace_period: 60s                                 # SIGTERM: token withdrawn, queue drained, exit 0
  healthcheck:   # healthy = model loaded (/readyz), so the student starts when the replicas can score
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
    interval: 15s
    start_period: 3600s                                  # a probe that passes ends it early; a first download of ~17 GB may take ~30 min

services:
  router:
    image: sopd-teacher:${SOPD_VERSION:-0.1.0}
    build: { context: ., dockerfile: deploy/teacher.Dockerfile }
    init: true
    restart: unless-stopped
    command: ["sopd", "router", "--listen", "tcp/0.0.0.0:7447", "--zenoh-config", "/etc/sopd/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/sopd/router.json5:ro
    secrets: [zenoh_users]
    # Loopback only by default: the services reach it as router:7447 on compose's network; set
    # SOPD_ROUTER_BIND=0.0.0.0 to let students on other hosts in (with TLS where the network is not trusted).
    ports: ["${SOPD_ROUTER_BIND:-127.0.0.1}:${SOPD_ROUTER_PORT:-7447}:7447"]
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
    # `--nproc-per-node gpu`: one rank per GPU the container sees, i.e. per id in SOPD_STUDENT_GPUS,
    # so the rank count and the reservation below cannot disagree. `--resume auto`: a restarted
    # container continues the run in --out from its last good checkpoint (or starts it).
    command: ["torchrun", "--standalone", "--nproc-per-node", "gpu",
              "-m", "sopd.cli", "student", "train", "--teacher", "zenoh:tcp/router:7447",
              "--model", "${SOPD_STUDENT_MODEL:-Qwen/Qwen2.5-VL-3B-Instruct}", "--data", "/data/${SOPD_DATA:-train.jsonl}",
              "--out", "/checkpoints/${SOPD_RUN:-sopd}", "--resume", "auto", "--method", "${SOPD_METHOD:-sopd}", "--save-every", "${SOPD_SAVE_EVERY:-200}",
              "--teacher-deadline", "1800"]
    environment:
      ZENOH_CONFIG: /run/secrets/zenoh_client.json5
      SOPD_TEACHER_TOKEN_FILE: /run/secrets/teacher_token   # for http:// teacher addresses
      HF_TOKEN_PATH: /run/secrets/hf_token
    secrets:
      - teacher_token
      - hf_token
      - source: zenoh_client
        target: zenoh_client.json5
    volumes:
      - models:/cache/huggingface
      - ${SOPD_LOCAL_MODELS:-./weights}:/models:ro
      - ${SOPD_DATA_DIR:-./data}:/data:ro
      - checkpoints:/checkpoints
    shm_size: 8gb                                         # torch DataLoader / NCCL shared memory
    # SIGTERM reaches torchrun (through init), which forwards it to the ranks and SIGKILLs them 30 s
    # later (torch 2.8's fixed shutdown timeout): the SIGTERM checkpoint must fit in those 30 s, and
    # a longer grace period here would not lengthen it. The --save-every checkpoints are the safe ones.
    stop_grace_period: 45s
    deploy:
      resources:
        reservations:
          # one id or a comma-separated list ("2,3"): Docker hands device_ids to the NVIDIA runtime
          # joined by commas (NVIDIA_VISIBLE_DEVICES), so one element "2,3" is the same as two
          devices: [{ driver: nvidia, device_ids: ["${SOPD_STUDENT_GPUS:-2}"], capabilities: [gpu] }]

volumes:
  models: {}        # the Hugging Face cache (HF_HOME): weights downloaded once, shared by the services
  checkpoints: {}   # the trainer's --out

secrets:
  teacher_token: { file: ./secrets/teacher_token }
  hf_token: { file: ./secrets/hf_token }            # a Hugging Face token for gated/private models; may be empty
  zenoh_users: { file: ./secrets/zenoh_users }
  zenoh_client: { file: ./secrets/zenoh_client.json5 }
