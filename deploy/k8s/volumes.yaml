# The training logs (MCAP files, read by every rank) and the checkpoints (one folder per
# rank: checkpoint, round copy, rounds.json, train.jsonl; rank 0 also model.onnx). Both must
# be mountable by every pod at once: ReadOnlyMany for the logs, ReadWriteMany for the
# checkpoints (NFS, CephFS, EFS or a cloud file store; set storageClassName to yours).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: occ-train-logs
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests:
      storage: 200Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: occ-train-checkpoints
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 10Gi
