# `kubectl apply -k deploy/k8s` (or `kubectl apply -f` on the three files).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - service.yaml
  - volumes.yaml
  - job.yaml
