# A throwaway pod that mounts the sopd-data claim read-write, to copy the training data in:
#   kubectl apply -f deploy/k8s/data-loader.yaml
#   kubectl wait --for=condition=Ready pod/sopd-data-loader
#   kubectl cp data/. sopd-data-loader:/data          # train.jsonl + the images it names
#   kubectl delete -f deploy/k8s/data-loader.yaml
# Not part of kustomization.yaml: it is a one-off. busybox has the tar that `kubectl cp` needs.
apiVersion: v1
kind: Pod
metadata:
  name: sopd-data-loader
  labels: { app.kubernetes.io/name: sopd-data-loader, app.kubernetes.io/part-of: sopd }
spec:
  restartPolicy: Never
  securityContext:
    runAsNonRoot: true
    runAsUser: 10001
    runAsGroup: 10001
    fsGroup: 10001                              # the files it writes are readable by the trainers (same uid/gid)
    seccompProfile: { type: RuntimeDefault }
  containers:
    - name: loader
      image: busybox:1.36
      command: ["sleep", "3600"]
      resources:
        requests: { cpu: 100m, memory: 64Mi }
        limits: { memory: 256Mi }
      securityContext: { allowPrivilegeEscalation: false, capabilities: { drop: [ALL] } }
      volumeMounts:
        - { name: data, mountPath: /data }
  volumes:
    - name: data
      persistentVolumeClaim: { claimName: sopd-data }
