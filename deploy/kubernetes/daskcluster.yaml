apiVersion: kubernetes.dask.org/v1
kind: DaskCluster
metadata:
  name: sweep
spec:
  worker:
    replicas: 8
    spec:
      containers:
        - name: worker
          image: "sweep:0.1.0"
          args: ["dask", "worker", "--name", "$(DASK_WORKER_NAME)", "--nthreads", "1", "--memory-limit", "0",
                 "--dashboard", "--dashboard-address", "8788"]
          env:
            - {name: OMP_NUM_THREADS, value: "1"}
            - {name: OPENBLAS_NUM_THREADS, value: "1"}
            - {name: MKL_NUM_THREADS, value: "1"}
          envFrom:
            - secretRef: {name: sweep-object-store, optional: true}
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "1", memory: 4Gi}
          volumeMounts:
            - {name: atlas, mountPath: /atlas}
      volumes:
        - name: atlas
          persistentVolumeClaim: {claimName: sweep-atlas}
  scheduler:
    spec:
      containers:
        - name: scheduler
          image: "sweep:0.1.0"
          args: ["dask", "scheduler"]
          ports:
            - {name: tcp-comm, containerPort: 8786, protocol: TCP}
            - {name: http-dashboard, containerPort: 8787, protocol: TCP}
          readinessProbe:
            httpGet: {port: http-dashboard, path: /health}
            initialDelaySeconds: 5
            periodSeconds: 10
    service:
      type: ClusterIP
      selector:
        dask.org/cluster-name: sweep
        dask.org/component: scheduler
      ports:
        - {name: tcp-comm, protocol: TCP, port: 8786, targetPort: tcp-comm}
        - {name: http-dashboard, protocol: TCP, port: 8787, targetPort: http-dashboard}
