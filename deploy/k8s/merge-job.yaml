# Joins the shards of sweep-job.yaml into /results/GRID/merged: trials.csv, summary.json and the
# figures, as the sweep unsharded writes them. Apply it once the sweep Job is complete:
#   kubectl wait --for=condition=complete --timeout=24h job/brace-sweep
#   kubectl apply -f deploy/k8s/merge-job.yaml
# It fails, after writing, when a trial is missing (summary.json's missing_trials names them).
# BRACE_GRID must match sweep-job.yaml's.
apiVersion: batch/v1
kind: Job
metadata:
  name: brace-sweep-merge
  labels:
    app.kubernetes.io/name: brace
    app.kubernetes.io/component: sweep-merge
spec:
  backoffLimit: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: brace
        app.kubernetes.io/component: sweep-merge
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: brace-sweep:latest
          imagePullPolicy: IfNotPresent
          env:
            - name: BRACE_GRID
              value: paper
          command: ["/bin/sh", "-c"]
          args:
            - exec brace sweep merge --out "/results/$BRACE_GRID/merged" /results/"$BRACE_GRID"/shard-*
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: brace-sweeps
