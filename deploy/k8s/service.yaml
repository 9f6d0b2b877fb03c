# The rendezvous of the training job: a headless Service, so that each pod of the Indexed
# Job has a stable DNS name, occ-train-<rank>.occ-train (the Job's pods set
# `subdomain: occ-train`). Rank 0 listens on 29500 for the rendezvous; every rank takes the
# other ranks' connections on 29501.
apiVersion: v1
kind: Service
metadata:
  name: occ-train
  labels:
    app.kubernetes.io/name: occ-train
spec:
  clusterIP: None
  # the ranks meet before any is "ready"
  publishNotReadyAddresses: true
  selector:
    batch.kubernetes.io/job-name: occ-train
  ports:
    - name: rendezvous
      port: 29500
      targetPort: 29500
    - name: data
      port: 29501
      targetPort: 29501
