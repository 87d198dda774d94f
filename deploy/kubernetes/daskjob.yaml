# One submitted campaign: the operator creates a cluster, runs the job pod, and removes the cluster after.
apiVersion: kubernetes.dask.org/v1
kind: DaskJob
metadata:
  name: sweep-campaign
spec:
  job:
    spec:
      restartPolicy: OnFailure
      containers:
        - name: job
          image: "sweep:0.1.0"
          workingDir: /atlas
          # DASK_SCHEDULER_ADDRESS is set by the operator for the job pod. One DaskJob of this name runs at a
          # time, so a lock left by its earlier pod (evicted: another host name) is replaced (--break-lock).
          # With an object store (store = "s3://..." in the spec) `sweep run` continues the atlas as well.
          command: ["sh", "-c"]
          args:
            - >-
              if [ -d /atlas/atlas.zarr ]; then
              sweep resume /atlas/atlas.zarr --scheduler "$DASK_SCHEDULER_ADDRESS" --break-lock --no-progress;
              else sweep run /spec/spec.toml --scheduler "$DASK_SCHEDULER_ADDRESS" --break-lock --no-progress; fi
          envFrom:
            - secretRef: {name: sweep-object-store, optional: true}
          volumeMounts:
            - {name: atlas, mountPath: /atlas}
            - {name: spec, mountPath: /spec}
      volumes:
        - name: atlas
          persistentVolumeClaim: {claimName: sweep-atlas}
        - name: spec
          configMap: {name: sweep-spec}
  cluster:
    spec:
      worker:
        replicas: 8
        spec:
          containers:
            - name: worker
              image: "sweep:0.1.0"
              args: ["dask", "worker", "--name", "$(DASK_WORKER_NAME)", "--nthreads", "1", "--memory-limit", "0"]
              env:
                - {name: OMP_NUM_THREADS, value: "1"}
                - {name: OPENBLAS_NUM_THREADS, value: "1"}
                - {name: MKL_NUM_THREADS, value: "1"}
              envFrom:
                - secretRef: {name: sweep-object-store, optional: true}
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
        service:
          type: ClusterIP
          selector:
            dask.org/cluster-name: sweep-campaign
            dask.org/component: scheduler
          ports:
            - {name: tcp-comm, protocol: TCP, port: 8786, targetPort: tcp-comm}
            - {name: http-dashboard, protocol: TCP, port: 8787, targetPort: http-dashboard}
