distributed:
  comm:
    require-encryption: true
    default-scheme: tls
    tls:
      ca-file: ca.pem
      scheduler:
        cert: sweep.pem
        key: sweep.key
      worker:
        cert: sweep.pem
        key: sweep.key
      client:
        cert: sweep.pem
        key: sweep.key
