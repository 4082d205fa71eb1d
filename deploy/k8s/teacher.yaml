# Teacher replicas: one GPU each. They announce themselves to the router (zenoh liveliness) once
# their model is loaded; students find them there. The Service is for HTTP clients (curl,
# `sopd teacher query`, students given http:// addresses), which need the bearer token.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sopd-teacher
  labels: { app.kubernetes.io/name: sopd-teacher, app.kubernetes.io/part-of: sopd }
spec:
  replicas: 2                                   # add replicas when teacher latency grows (docs/DEPLOY.md)
  selector: { matchLabels: { app.kubernetes.io/name: sopd-teacher } }
  # One replica at a time is stopped, then its new pod takes the freed GPU: a surge pod (maxSurge 1)
  # would need a spare GPU and stay Pending on a full pool, and the rollout with it. Students keep
  # scoring on the other replicas (a stopped replica withdraws its token before it drains).
  strategy: { type: RollingUpdate, rollingUpdate: { maxSurge: 0, maxUnavailable: 1 } }
  # A new pod is "progressing" until /readyz: on a cold cache that includes downloading ~17 GB of
  # weights (about 30 min at 10 MB/s); the default 600 s would mark the rollout failed meanwhile.
  progressDeadlineSeconds: 3600
  template:
    metadata:
      labels: { app.kubernetes.io/name: sopd-teacher, app.kubernetes.io/part-of: sopd }
    spec:
      terminationGracePeriodSeconds: 60         # SIGTERM: token withdrawn, queue drained, then exit 0
      # the "restricted" Pod Security Standard: non-root, RuntimeDefault seccomp, no escalation, no capabilities
      securityContext: { runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, seccompProfile: { type: RuntimeDefault } }
      # GPU nodes: the label the NVIDIA GPU operator / feature discovery sets, and the taint GPU node
      # pools commonly carry; change both to your cluster's.
      nodeSelector: { nvidia.com/gpu.present: "true" }
      tolerations: [{ key: nvidia.com/gpu, operator: Exists, effect: NoSchedule }]
      containers:
        - name: teacher
          image: sopd-teacher:0.1.0
          command: ["sopd", "teacher", "serve", "--model", "$(SOPD_TEACHER_MODEL)", "--host", "0.0.0.0", "--port", "8000",
                    "--dtype", "bfloat16", "--max-batch-tokens", "$(SOPD_MAX_BATCH_TOKENS)",
                    "--zenoh-connect", "$(SOPD_ROUTER)", "--zenoh-config", "/etc/sopd/zenoh/client.json5",
                    "--replica-id", "$(POD_NAME)", "--teacher-token-file", "/run/secrets/sopd/token"]
          envFrom: [{ configMapRef: { name: sopd-config } }]
          env:
            - name: POD_NAME
              valueFrom: { fieldRef: { fieldPath: metadata.name } }
          ports: [{ name: http, containerPort: 8000 }]
          resources:
            requests: { cpu: "4", memory: 48Gi, nvidia.com/gpu: 1 }
            limits: { memory: 64Gi, nvidia.com/gpu: 1 }
          # /healthz answers once the socket is bound, /readyz once the model is in memory; neither needs the token.
          startupProbe: { httpGet: { path: /healthz, port: http }, periodSeconds: 5, failureThreshold: 60 }
          readinessProbe: { httpGet: { path: /readyz, port: http }, periodSeconds: 5, failureThreshold: 3 }
          livenessProbe: { httpGet: { path: /healthz, port: http }, periodSeconds: 20, failureThreshold: 3 }
          securityContext: { allowPrivilegeEscalation: false, capabilities: { drop: [ALL] } }
          volumeMounts:
            - { name: hf-cache, mountPath: /cache/huggingface }
            - { name: token, mountPath: /run/secrets/sopd, readOnly: true }
            - { name: hf-token, mountPath: /run/secrets/hf, readOnly: true }
            - { name: zenoh, mountPath: /etc/sopd/zenoh, readOnly: true }
            - { name: shm, mountPath: /dev/shm }
      volumes:
        - name: hf-cache
          persistentVolumeClaim: { claimName: sopd-hf-cache }
        - name: token
          secret: { secretName: sopd-teacher-token, items: [{ key: token, path: token }] }
        - name: hf-token                      # optional: the pod starts without it (anonymous downloads)
          secret: { secretName: sopd-hf-token, optional: true, items: [{ key: token, path: token }] }
        - name: zenoh
          secret: { secretName: sopd-zenoh, items: [{ key: client.json5, path: client.json5 }] }
        - name: shm
          emptyDir: { medium: Memory, sizeLimit: 2Gi }
---
apiVersion: v1
kind: Service
metadata:
  name: sopd-teacher
  labels: { app.kubernetes.io/name: sopd-teacher, app.kubernetes.io/part-of: sopd }
spec:
  selector: { app.kubernetes.io/name: sopd-teacher }
  ports: [{ name: http, port: 8000, targetPort: http }]
---
# Voluntary disruptions (node drains, cluster upgrades) take at most one replica at a time, so the
# pool keeps scoring; the rolling update above is bounded the same way.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: sopd-teacher
  labels: { app.kubernetes.io/name: sopd-teacher, app.kubernetes.io/part-of: sopd }
spec:
  maxUnavailable: 1
  selector: { matchLabels: { app.kubernetes.io/name: sopd-teacher } }
