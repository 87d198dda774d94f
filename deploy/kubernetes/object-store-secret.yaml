# Credentials for an atlas in object storage (store = "s3://bucket/atlas.zarr" in the spec)
apiVersion: v1
kind: Secret
metadata:
  name: sweep-object-store
type: Opaque
stringData:
  AWS_ACCESS_KEY_ID: "replace-me"
  AWS_SECRET_ACCESS_KEY: "replace-me"
  AWS_ENDPOINT_URL: "https://s3.example.org"
