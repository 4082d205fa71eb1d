# The student trainers: an Indexed Job of NNODES pods (one per node), each running one torchrun
# with 8 ranks; pod 0 is the rendezvous host, reached through the headless Service below.
# Every rank finds the teacher replicas through the router (zenoh:tcp/sopd-router:7447).
apiVersion: v1
kind: Service
metadata:
  name: sopd-student
  labels: { app.kubernetes.io/name: sopd-student, app.kubernetes.io/part-of: sopd }
spec:
  clusterIP: None                               # headless: pods get DNS names sopd-student-N.sopd-student
  selector: { app.kubernetes.io/name: sopd-student }
  ports: [{ name: rendezvous, port: 29500 }]
---
apiVersion: batch/v1
kind: Job
metadata:
  name: sopd-student
  labels: { app.kubernetes.io/name: sopd-student, app.kubernetes.io/part-of: sopd }
spec:
  completionMode: Indexed
  completions: 2                                # = NNODES below
  parallelism: 2
  backoffLimit: 0                               # a failed rank fails the job; run it again and --resume auto continues it
  # Created suspended (kustomization.yaml creates it with the rest): start it once the sopd-data
  # claim is filled and the replicas are ready, with
  #   kubectl patch job sopd-student --type=merge -p '{"spec":{"suspend":false}}'
  suspend: true
  template:
    metadata:
      labels: { app.kubernetes.io/name: sopd-student, app.kubernetes.io/part-of: sopd }
    spec:
      subdomain: sopd-student
      restartPolicy: Never
      # SIGTERM goes to torchrun, which forwards it to the ranks and SIGKILLs them 30 s later (torch
      # 2.8's fixed shutdown timeout): a rank finishes its step and checkpoints if that fits (exit
      # 143). A longer grace period would not lengthen those 30 s; --save-every is what to count on.
      terminationGracePeriodSeconds: 60
      # the "restricted" Pod Security Standard: non-root, RuntimeDefault seccomp, no escalation, no capabilities
      securityContext: { runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, seccompProfile: { type: RuntimeDefault } }
      nodeSelector: { nvidia.com/gpu.present: "true" }   # as in teacher.yaml: change to your GPU nodes' label and taint
      tolerations: [{ key: nvidia.com/gpu, operator: Exists, effect: NoSchedule }]
      containers:
        - name: trainer
          image: sopd-student:0.1.0
          command: ["torchrun", "--nnodes", "$(NNODES)", "--nproc-per-node", "$(GPUS_PER_NODE)", "--node-rank", "$(NODE_RANK)",
                    "--master-addr", "sopd-student-0.sopd-student", "--master-port", "29500",
                    "-m", "sopd.cli", "student", "train", "--teacher", "zenoh:$(SOPD_ROUTER)",
                    "--model", "$(SOPD_STUDENT_MODEL)", "--data", "/data/train.jsonl", "--out", "/checkpoints/sopd",
                    "--resume", "auto", "--method", "$(SOPD_METHOD)", "--save-every", "200", "--teacher-deadline", "1800"]
          envFrom: [{ configMapRef: { name: sopd-config } }]
          env:
            - { name: NNODES, value: "2" }
            - { name: GPUS_PER_NODE, value: "8" }
            - name: NODE_RANK
              valueFrom: { fieldRef: { fieldPath: "metadata.annotations['batch.kubernetes.io/job-completion-index']" } }
            - { name: ZENOH_CONFIG, value: /etc/sopd/zenoh/client.json5 }
            - { name: SOPD_TEACHER_TOKEN_FILE, value: /run/secrets/sopd/token }   # for http:// teacher addresses
          resources:
            requests: { cpu: "32", memory: 256Gi, nvidia.com/gpu: 8 }
            limits: { memory: 384Gi, nvidia.com/gpu: 8 }
          securityContext: { allowPrivilegeEscalation: false, capabilities: { drop: [ALL] } }
          volumeMounts:
            - { name: hf-cache, mountPath: /cache/huggingface }
            - { name: checkpoints, mountPath: /checkpoints }
            - { name: data, mountPath: /data, readOnly: true }
            - { name: token, mountPath: /run/secrets/sopd, readOnly: true }
            - { name: hf-token, mountPath: /run/secrets/hf, readOnly: true }
            - { name: zenoh, mountPath: /etc/sopd/zenoh, readOnly: true }
            - { name: shm, mountPath: /dev/shm }
      volumes:
        - name: hf-cache
          persistentVolumeClaim: { claimName: sopd-hf-cache }
        - name: checkpoints
          persistentVolumeClaim: { claimName: sopd-checkpoints }
        - name: data
          persistentVolumeClaim: { claimName: sopd-data, readOnly: true }   # your training data (JSONL + images)
        - name: token
          secret: { secretName: sopd-teacher-token, items: [{ key: token, path: token }] }
        - name: hf-token                      # optional: the pod starts without it (anonymous downloads)
          secret: { secretName: sopd-hf-token, optional: true, items: [{ key: token, path: token }] }
        - name: zenoh
          secret: { secretName: sopd-zenoh, items: [{ key: client.json5, path: client.json5 }] }
        - name: shm
          emptyDir: { medium: Memory, sizeLimit: 16Gi }
