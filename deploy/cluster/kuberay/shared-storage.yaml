# The volume every Ray pod mounts at /data: shards (/data/<task>/shards, written once by
# python -m actors.convert or learner.main's shard preparation), run directories (/data/runs) and
# Prometheus's storage. ReadWriteMany: the learner writes runs while env actors read level assets.
# Pick a storage class your cluster offers for shared file systems (EFS, Filestore, Azure Files, NFS).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: gp2e-shared-data
  labels:
    app.kubernetes.io/name: gp2e
spec:
  accessModes: [ReadWriteMany]
  storageClassName: shared-files
  resources:
    requests:
      storage: 500Gi
