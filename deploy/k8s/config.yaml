# Settings shared by the sopd workloads, and the zenoh router's config file (no secrets here:
# the bearer token and the zenoh passwords are in Secrets; see deploy/README.md for how to make them).
apiVersion: v1
kind: ConfigMap
metadata:
  name: sopd-config
  labels: { app.kubernetes.io/part-of: sopd }
data:
  SOPD_TEACHER_MODEL: Qwen/Qwen3-VL-8B-Instruct
  SOPD_STUDENT_MODEL: Qwen/Qwen2.5-VL-3B-Instruct
  SOPD_ROUTER: tcp/sopd-router:7447
  SOPD_MAX_BATCH_TOKENS: "16384"
  SOPD_METHOD: sopd
  HF_HOME: /cache/huggingface
  # huggingface_hub reads its token from this file: the optional sopd-hf-token Secret (gated or
  # private models); without the Secret the file is absent and downloads are anonymous
  HF_TOKEN_PATH: /run/secrets/hf/token
  TOKENIZERS_PARALLELISM: "false"
  # the same file as deploy/zenoh/router.json5
  router.json5: |
    {
      mode: "router",
      scouting: { multicast: { enabled: false } },
      transport: { auth: { usrpwd: { dictionary_file: "/run/secrets/zenoh_users" } } },
    }
---
# The claims: the weights cache (HF_HOME) shared by every replica, the trainers' checkpoints, and
# the training data. ReadWriteMany (NFS, CephFS, a cloud file store; set storageClassName to one of
# your cluster's RWX classes, or leave it out for the default class); with ReadWriteOnce storage give
# each replica its own cache claim.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: sopd-hf-cache
  labels: { app.kubernetes.io/part-of: sopd }
spec:
  accessModes: [ReadWriteMany]
  resources: { requests: { storage: 100Gi } }
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: sopd-checkpoints
  labels: { app.kubernetes.io/part-of: sopd }
spec:
  accessModes: [ReadWriteMany]
  resources: { requests: { storage: 200Gi } }
---
# The training data the Job reads at /data (read-only there): train.jsonl and the images it names,
# paths relative to the JSONL file. Fill it once before starting the Job, e.g. through the
# throwaway pod in data-loader.yaml (deploy/README.md: `kubectl cp data/. sopd-data-loader:/data`).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: sopd-data
  labels: { app.kubernetes.io/part-of: sopd }
spec:
  accessModes: [ReadWriteMany]
  resources: { requests: { storage: 50Gi } }
