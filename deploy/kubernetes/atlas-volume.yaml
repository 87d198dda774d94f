apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: sweep-atlas
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
