# Data-parallel training: one pod per rank (an Indexed Job; the pod's index is its rank).
# Every rank runs its own graph over its share of the logs, and the ranks sum their
# gradients every batch (occ train --rank R --world N --coordinator occ-train-0.occ-train:29500).
# To change the number of ranks, set completions, parallelism and --world together.
apiVersion: batch/v1
kind: Job
metadata:
  name: occ-train
  labels:
    app.kubernetes.io/name: occ-train
spec:
  completionMode: Indexed
  completions: 2
  parallelism: 2
  # A rank that fails stops the job: the other ranks' all-reduce times out and they fail
  # too. Run the Job again (delete and apply): every rank resumes from its last round.
  backoffLimit: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: occ-train
    spec:
      subdomain: occ-train
      restartPolicy: Never
      containers:
        - name: occ
          # built from deploy/k8s/Dockerfile (README.md there)
          image: occ:0.1.0
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec occ train /opt/occ/deploy/train.toml
              --log /logs/*.mcap
              --epochs 6
              --out /checkpoints/rank-${JOB_COMPLETION_INDEX}
              --rank ${JOB_COMPLETION_INDEX} --world 2
              --coordinator occ-train-0.occ-train:29500
              --advertise ${HOSTNAME}.occ-train --data-port 29501
              --collective-timeout-s 600
              --resume
          env:
            - name: OCC_LOG
              value: info
          ports:
            - name: rendezvous
              containerPort: 29500
            - name: data
              containerPort: 29501
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
            limits:
              memory: 16Gi
          volumeMounts:
            - name: logs
              mountPath: /logs
              readOnly: true
            - name: checkpoints
              mountPath: /checkpoints
            # iceoryx2 shared memory: the default 64 MiB /dev/shm is too small for the
            # train graph's queues
            - name: shm
              mountPath: /dev/shm
      volumes:
        - name: logs
          persistentVolumeClaim:
            claimName: occ-train-logs
            readOnly: true
        - name: checkpoints
          persistentVolumeClaim:
            claimName: occ-train-checkpoints
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 2Gi
