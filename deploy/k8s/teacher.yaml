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
  strategy: { type: RollingUpdate, rollingUpdate: { maxUnavailable: 0, maxSurge: 1 } }
  template:
    metadata:
      labels: { app.kubernetes.io/name: sopd-teacher, app.kubernetes.io/part-of: sopd }
    spec:
      terminationGracePeriodSeconds: 60         # SIGTERM: token withdrawn, queue drained, then exit 0
      securityContext: { runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001 }
      containers:
        - name: teacher
          image: sopd-teacher:0.1.0
          command: ["sopd", "teacher", "serve", "--model", "$(SOPD_TEACHER_MODEL)", "--host", "0.0.0.0", "--port", "8000",
                    "--dtype", "bfloat16", "--max-batch-tokens", "$(SOPD_MAX_BATCH_TOKENS)",
                    "--zenoh-connect", "$(SOPD_ROUTER)", "--zenoh-config", "/etc/sopd/zenoh/client.json5",
                    "--replica-id", "$(POD_NAME)", "--token-file", "/run/secrets/sopd/token"]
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
            - { name: zenoh, mountPath: /etc/sopd/zenoh, readOnly: true }
            - { name: shm, mountPath: /dev/shm }
      volumes:
        - name: hf-cache
          persistentVolumeClaim: { claimName: sopd-hf-cache }
        - name: token
          secret: { secretName: sopd-teacher-token, items: [{ key: token, path: token }] }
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
