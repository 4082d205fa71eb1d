# Everything but the one-off data-loader.yaml, with the images set to your registry's:
#   kubectl apply -k deploy/k8s
# Change newName / newTag below (or `kustomize edit set image sopd-teacher=REGISTRY/sopd-teacher:TAG`).
# The student Job is created suspended: deploy/README.md says when to start it.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - config.yaml
  - router.yaml
  - teacher.yaml
  - student-job.yaml
images:
  - name: sopd-teacher
    newName: registry.example.com/sopd/sopd-teacher
    newTag: 0.1.0
  - name: sopd-student
    newName: registry.example.com/sopd/sopd-student
    newTag: 0.1.0
