# KubeRay RayJob: one GP2E training run (python -m learner.main) on its own RayCluster, which KubeRay
# creates for the job and deletes when it finishes. The cluster spec is raycluster.yaml's (the test
# suite checks that they stay equal); create the gp2e-ray-auth-token secret and shared-storage.yaml
# first, as raycluster.yaml says. Runs land on the shared volume under /data/runs.
#   kubectl apply -f deploy/cluster/kuberay/rayjob.yaml
#   kubectl logs -f job/gp2e-fill          # the learner's output
# More env actors: raise eval.num_actors below and the gpu-env-actors maxReplicas; the autoscaler adds
# GPU pods as the evaluator asks for actors.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: gp2e-fill
  labels:
    app.kubernetes.io/name: gp2e
spec:
  submissionMode: K8sJobMode
  entrypoint: >-
    python -m learner.main --config configs/tasks/fill.toml --config configs/methods/method_IV.toml
    --set data.shards=/data/Fill-v0/shards --set run.out_dir=/data/runs
    --set eval.num_actors=8 --set eval.actor_num_cpus=4 --set eval.actor_num_gpus=1
    --set metrics.host=0.0.0.0
  # The job package is the image's /app without data, runs, caches, the virtualenv or a linked token (the
  # same excludes as configs/ray_runtime_env.yaml; a leading "/" anchors at /app, so common/data/ stays),
  # so every node runs the submitted code.
  runtimeEnvYAML: |
    working_dir: /app
    excludes: ["/.git", "/.venv", "/.cache", "/runs", "/data", "/demos", "/shards", "__pycache__", "*.pt", "*.h5", "*.msgpack", "/deploy/prometheus/ray_auth_token"]
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  activeDeadlineSeconds: 259200
  rayClusterSpec:
    rayVersion: 2.61.0
    enableInTreeAutoscaling: true
    authOptions:
      mode: token
      secretName: gp2e-ray-auth-token
    headGroupSpec:
      rayStartParams:
        num-cpus: '0'
        num-gpus: '0'
        dashboard-host: 0.0.0.0
        metrics-export-port: '8080'
      template:
        metadata:
          labels:
            app.kubernetes.io/part-of: gp2e
        spec:
          containers:
          - name: ray-head
            image: gp2e-service:latest
            workingDir: /app
            ports:
            - containerPort: 6379
              name: gcs-server
            - containerPort: 8265
              name: dashboard
            - containerPort: 10001
              name: client
            - containerPort: 8080
              name: metrics
            - containerPort: 9400
              name: learner-metrics
            resources:
              requests:
                cpu: '8'
                memory: 48Gi
                nvidia.com/gpu: 1
              limits:
                cpu: '8'
                memory: 48Gi
                nvidia.com/gpu: 1
            volumeMounts:
            - name: shared-data
              mountPath: /data
            - name: dshm
              mountPath: /dev/shm
          tolerations:
          - key: nvidia.com/gpu
            operator: Exists
            effect: NoSchedule
          volumes:
          - name: shared-data
            persistentVolumeClaim:
              claimName: gp2e-shared-data
          - name: dshm
            emptyDir:
              medium: Memory
              sizeLimit: 8Gi
    workerGroupSpecs:
    - groupName: cpu-env-actors
      replicas: 2
      minReplicas: 0
      maxReplicas: 16
      rayStartParams:
        num-cpus: '16'
        metrics-export-port: '8080'
      template:
        metadata:
          labels:
            app.kubernetes.io/part-of: gp2e
        spec:
          containers:
          - name: ray-worker
            image: gp2e-service:latest
            workingDir: /app
            ports:
            - containerPort: 8080
              name: metrics
            resources:
              requests:
                cpu: '16'
                memory: 32Gi
              limits:
                cpu: '16'
                memory: 32Gi
            volumeMounts:
            - name: shared-data
              mountPath: /data
            - name: dshm
              mountPath: /dev/shm
          volumes:
          - name: shared-data
            persistentVolumeClaim:
              claimName: gp2e-shared-data
          - name: dshm
            emptyDir:
              medium: Memory
              sizeLimit: 8Gi
    - groupName: gpu-env-actors
      replicas: 0
      minReplicas: 0
      maxReplicas: 8
      rayStartParams:
        num-cpus: '4'
        num-gpus: '1'
        metrics-export-port: '8080'
      template:
        metadata:
          labels:
            app.kubernetes.io/part-of: gp2e
        spec:
          containers:
          - name: ray-worker
            image: gp2e-service:latest
            workingDir: /app
            ports:
            - containerPort: 8080
              name: metrics
            resources:
              requests:
                cpu: '4'
                memory: 24Gi
                nvidia.com/gpu: 1
              limits:
                cpu: '4'
                memory: 24Gi
                nvidia.com/gpu: 1
            volumeMounts:
            - name: shared-data
              mountPath: /data
            - name: dshm
              mountPath: /dev/shm
          tolerations:
          - key: nvidia.com/gpu
            operator: Exists
            effect: NoSchedule
          volumes:
          - name: shared-data
            persistentVolumeClaim:
              claimName: gp2e-shared-data
          - name: dshm
            emptyDir:
              medium: Memory
              sizeLimit: 8Gi
