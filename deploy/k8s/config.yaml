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
  TOKENIZERS_PARALLELISM: "false"
  # the same file as deploy/zenoh/router.json5
  router.json5: |
    {
      mode: "router",
      scouting: { multicast: { enabled: false } },
      transport: { auth: { usrpwd: { dictionary_file: "/run/secrets/zenoh_users" } } },
    }
---
# The weights cache (HF_HOME) shared by every replica, and the trainers' checkpoints. ReadWriteMany
# (NFS, CephFS, a cloud file store); with ReadWriteOnce storage give each replica its own claim.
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
