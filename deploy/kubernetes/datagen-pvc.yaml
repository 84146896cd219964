# Where the datagen Job (datagen-job.yaml) writes its shards. Every shard pod writes its own
# folder, possibly from different nodes at once: ReadWriteMany storage (NFS, CephFS, a cloud
# file store); with ReadWriteOnce, set the Job's parallelism to what one node runs.
# Size: about 370 MB per million samples (models/README.md), so 8 M samples ≈ 3 GB; the rest
# is room for a second dataset.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: taco-datasets
  labels:
    app.kubernetes.io/name: taco-datagen
    app.kubernetes.io/part-of: taco
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 8Gi
