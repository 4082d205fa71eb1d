# The zenoh router: replicas and students meet here (one replica of it is enough: it only routes;
# the upstream eclipse/zenoh image running `zenohd -c /etc/sopd/router.json5` does the same job).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sopd-router
  labels: { app.kubernetes.io/name: sopd-router, app.kubernetes.io/part-of: sopd }
spec:
  replicas: 1                                   # one router: replicas and students meet on it
  # Recreate, not RollingUpdate: a rolling update would run a second router behind the same Service
  # for a while, and clients connected to different routers would not see each other.
  strategy: { type: Recreate }
  selector: { matchLabels: { app.kubernetes.io/name: sopd-router } }
  template:
    metadata:
      labels: { app.kubernetes.io/name: sopd-router, app.kubernetes.io/part-of: sopd }
    spec:
      # the "restricted" Pod Security Standard: non-root, RuntimeDefault seccomp, no escalation, no capabilities
      securityContext: { runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, seccompProfile: { type: RuntimeDefault } }
      containers:
        - name: router
          image: sopd-teacher:0.1.0
          command: ["sopd", "router", "--listen", "tcp/0.0.0.0:7447", "--zenoh-config", "/etc/sopd/router.json5"]
          ports: [{ name: zenoh, containerPort: 7447 }]
          readinessProbe: { tcpSocket: { port: zenoh }, periodSeconds: 5 }
          livenessProbe: { tcpSocket: { port: zenoh }, periodSeconds: 20 }
          resources:
            requests: { cpu: "1", memory: 512Mi }
            limits: { memory: 2Gi }
          securityContext: { allowPrivilegeEscalation: false, capabilities: { drop: [ALL] } }
          volumeMounts:
            - { name: config, mountPath: /etc/sopd/router.json5, subPath: router.json5, readOnly: true }
            - { name: zenoh-users, mountPath: /run/secrets/zenoh_users, subPath: users, readOnly: true }
      volumes:
        - name: config
          configMap: { name: sopd-config, items: [{ key: router.json5, path: router.json5 }] }
        - name: zenoh-users
          secret: { secretName: sopd-zenoh, items: [{ key: users, path: users }] }
---
apiVersion: v1
kind: Service
metadata:
  name: sopd-router
  labels: { app.kubernetes.io/name: sopd-router, app.kubernetes.io/part-of: sopd }
spec:
  selector: { app.kubernetes.io/name: sopd-router }
  ports: [{ name: zenoh, port: 7447, targetPort: zenoh }]
