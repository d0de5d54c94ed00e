# Kubernetes Indexed Job: `completions` workers split one experiment plan with --shard k/n.
# JOB_COMPLETION_INDEX is k; keep completions = parallelism = N and the --shard N in step.
# Datasets and outputs live on a ReadWriteMany volume (NFS, CephFS, EFS, Filestore...);
# a pod that is evicted restarts (backoffLimitPerIndex) and resumes its cells.
#   kubectl apply -f scripts/scale-out/k8s-indexed-job.yaml
#   kubectl logs -l job-name=grasplab-table2 --prefix
# Afterwards: kubectl run --rm -it report --image=... -- grasplab experiment report /data/exp/paper-table2
apiVersion: batch/v1
kind: Job
metadata:
  name: grasplab-table2
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: worker
          image: ghcr.io/your-org/grasplab:latest   # an image with the release binary and the repository's configs/
          workingDir: /work/grasplab
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec grasplab experiment run configs/experiments/paper-table2.toml
              --out /data/exp/paper-table2 --shard "${JOB_COMPLETION_INDEX}/8"
          env:
            - name: GRASPLAB_KERNEL_CACHE
              value: /cache/cubecl
          resources:
            limits:
              nvidia.com/gpu: 1
              cpu: "8"
              memory: 32Gi
          volumeMounts:
            - name: shared
              mountPath: /data
            - name: cache
              mountPath: /cache
            # the plan's dataset paths (data/...) resolve under the working directory
            - name: shared
              mountPath: /work/grasplab/data
              subPath: datasets
      volumes:
        - name: shared
          persistentVolumeClaim:
            claimName: grasplab-shared   # ReadWriteMany
        - name: cache
          emptyDir: {}
