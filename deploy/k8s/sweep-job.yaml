# A brace push sweep as a Kubernetes Indexed Job: pod K runs shard K of N (`brace sweep --shard k8s`,
# K from JOB_COMPLETION_INDEX) into /results/GRID/shard-K on a shared volume. A pod that fails is
# retried on the same shard directory, which resumes where it stopped. Once the Job is complete,
# merge-job.yaml joins the shards (see the README, "Sweeps on a cluster").
# The image is brace-sweep (./scripts/containers.sh build): the simulator image with the brace
# binary, since every trial runs its own simulator beside its services. Load it into the cluster's
# nodes (or push it to your registry and change `image`).
# Change together: BRACE_SHARDS and `completions`; `--jobs` and the CPU request.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: brace-sweeps
  labels:
    app.kubernetes.io/name: brace
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 1Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: brace-sweep
  labels:
    app.kubernetes.io/name: brace
    app.kubernetes.io/component: sweep
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 4
  backoffLimit: 16
  template:
    metadata:
      labels:
        app.kubernetes.io/name: brace
        app.kubernetes.io/component: sweep
    spec:
      restartPolicy: Never
      containers:
        - name: sweep
          image: brace-sweep:latest
          imagePullPolicy: IfNotPresent
          env:
            - name: BRACE_GRID
              value: paper
            - name: BRACE_CONTROLLER
              value: srb-mpc-hlip
            - name: BRACE_SHARDS
              value: "8"
            # More `brace sweep` flags, e.g. --only 'v0\.5-'.
            - name: BRACE_SWEEP_ARGS
              value: ""
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec brace sweep --grid "$BRACE_GRID" --controller "$BRACE_CONTROLLER" --jobs 2
              --shard k8s --shards "$BRACE_SHARDS" --out "/results/$BRACE_GRID/shard-$JOB_COMPLETION_INDEX"
              --no-plots $BRACE_SWEEP_ARGS
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 4Gi
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: brace-sweeps
