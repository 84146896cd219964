# A predictor dataset generated in N shards by an Indexed Job: pod i runs
#   taco-sim datagen --samples 8000000 --seed 8 --shard i/N --out /data/train8m/shard-i
# and the N shards, concatenated in index order, are exactly the dataset of one
# `taco-sim datagen --samples 8000000 --seed 8` run (README.md, "Dataset generation"; tested in
# client/taco-sim-cli/tests/cli.rs). Each shard writes its own .npy files and manifest.json.
#
# It is created suspended, so that `kubectl apply -k deploy/kubernetes` does not start 8 M
# samples of work. Start it with
#   kubectl -n taco patch job taco-datagen --type=merge -p '{"spec":{"suspend":false}}'
# and follow it with `kubectl -n taco get pods -l job-name=taco-datagen`. A Job's template
# cannot be changed once created: delete it to run another dataset.
#
# Image: taco-sim is not in the taco-server image (the root Dockerfile builds only
# taco-server). Build deploy/taco-sim.Dockerfile from the repository root:
#   docker build -f deploy/taco-sim.Dockerfile -t taco-sim:latest .
# (the `taco-sim` binary only, no ONNX Runtime: datagen runs the simulator alone).
apiVersion: batch/v1
kind: Job
metadata:
  name: taco-datagen
  labels:
    app.kubernetes.io/name: taco-datagen
    app.kubernetes.io/part-of: taco
spec:
  suspend: true
  completionMode: Indexed
  # N: keep completions and the `/8` of --shard below equal.
  completions: 8
  parallelism: 4
  backoffLimit: 8
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: taco-datagen
        app.kubernetes.io/part-of: taco
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # The volume's files belong to group 10001 (for volume types that support it).
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: datagen
          image: taco-sim:latest
          imagePullPolicy: IfNotPresent
          command: ["taco-sim"]
          # $(JOB_COMPLETION_INDEX) is expanded by Kubernetes from the container's environment
          # (no shell in between): the Job controller sets JOB_COMPLETION_INDEX in every pod of
          # an Indexed Job; it is declared below as well, from the same annotation, so that the
          # expansion does not depend on that injection.
          args:
            - datagen
            - --samples
            - "8000000"
            - --seed
            - "8"
            - --shard
            - $(JOB_COMPLETION_INDEX)/8
            - --out
            - /data/train8m/shard-$(JOB_COMPLETION_INDEX)
          env:
            - name: JOB_COMPLETION_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
          # Rayon uses every core it is given. Measured on 2 cores (README.md, "Dataset
          # generation"): 43 200–59 500 samples/s, so a 1 M-sample shard takes about 20 s; peak
          # RSS 103 MB for a whole 8 M run (the samples stream to disk block by block, so a
          # shard needs no more).
          resources:
            requests:
              cpu: "2"
              memory: 256Mi
            limits:
              cpu: "2"
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            - name: datasets
              mountPath: /data
      volumes:
        - name: datasets
          persistentVolumeClaim:
            claimName: taco-datasets
