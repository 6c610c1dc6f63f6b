# KubeRay RayCluster for the GP2E service (KubeRay >= 1.6, Ray 2.61, image built from deploy/Dockerfile
# with --build-arg GP2E_CUDA=1: ManiSkill2's Warp built with CUDA; the same image serves the CPU pods).
#
# Before applying:
#   kubectl create secret generic gp2e-ray-auth-token \
#     --from-literal=auth_token="$(python3 -c 'import secrets; print(secrets.token_hex(32))')"
#   kubectl apply -f deploy/cluster/kuberay/shared-storage.yaml   # the shards and runs volume
#   kubectl apply -f deploy/cluster/kuberay/raycluster.yaml
# The head runs the learner (python -m learner.main, on its GPU) and advertises no CPUs or GPUs to Ray,
# so env actors go to the worker groups: cpu-env-actors (eval.actor_num_cpus) and gpu-env-actors
# (one GPU per env actor, eval.actor_num_gpus=1). Ray's token auth is on (authOptions), with the
# secret above so that Prometheus can read the same token (monitoring.yaml). Every pod carries the label
# app.kubernetes.io/part-of=gp2e, which monitoring.yaml selects on (a RayJob's cluster gets a generated
# name, so ray.io/cluster cannot). Each pod gets a memory-backed /dev/shm for Ray's object store.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: gp2e
  labels:
    app.kubernetes.io/name: gp2e
spec:
  rayVersion: "2.61.0"
  enableInTreeAutoscaling: true
  authOptions:
    mode: token
    secretName: gp2e-ray-auth-token
  headGroupSpec:
    rayStartParams:
      num-cpus: "0"
      num-gpus: "0"
      # Inside the pod network only (KubeRay's job submitter and the head service reach it there).
      dashboard-host: "0.0.0.0"
      metrics-export-port: "8080"
    template:
      metadata:
        labels: {app.kubernetes.io/part-of: gp2e}
      spec:
        containers:
          - name: ray-head
            image: gp2e-service:latest
            workingDir: /app
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
              - {containerPort: 8080, name: metrics}
              - {containerPort: 9400, name: learner-metrics}
            resources:
              requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: 1}
              limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: 1}
            volumeMounts:
              - {name: shared-data, mountPath: /data}
              - {name: dshm, mountPath: /dev/shm}
        tolerations:
          - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
        volumes:
          - name: shared-data
            persistentVolumeClaim: {claimName: gp2e-shared-data}
          - name: dshm
            emptyDir: {medium: Memory, sizeLimit: 8Gi}
  workerGroupSpecs:
    - groupName: cpu-env-actors
      replicas: 2
      minReplicas: 0
      maxReplicas: 16
      rayStartParams:
        num-cpus: "16"
        metrics-export-port: "8080"
      template:
        metadata:
          labels: {app.kubernetes.io/part-of: gp2e}
        spec:
          containers:
            - name: ray-worker
              image: gp2e-service:latest
              workingDir: /app
              ports:
                - {containerPort: 8080, name: metrics}
              resources:
                requests: {cpu: "16", memory: 32Gi}
                limits: {cpu: "16", memory: 32Gi}
              volumeMounts:
                - {name: shared-data, mountPath: /data}
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: shared-data
              persistentVolumeClaim: {claimName: gp2e-shared-data}
            - name: dshm
              emptyDir: {medium: Memory, sizeLimit: 8Gi}
    - groupName: gpu-env-actors
      replicas: 0
      minReplicas: 0
      maxReplicas: 8
      rayStartParams:
        num-cpus: "4"
        num-gpus: "1"
        metrics-export-port: "8080"
      template:
        metadata:
          labels: {app.kubernetes.io/part-of: gp2e}
        spec:
          containers:
            - name: ray-worker
              image: gp2e-service:latest
              workingDir: /app
              ports:
                - {containerPort: 8080, name: metrics}
              resources:
                requests: {cpu: "4", memory: 24Gi, nvidia.com/gpu: 1}
                limits: {cpu: "4", memory: 24Gi, nvidia.com/gpu: 1}
              volumeMounts:
                - {name: shared-data, mountPath: /data}
                - {name: dshm, mountPath: /dev/shm}
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
          volumes:
            - name: shared-data
              persistentVolumeClaim: {claimName: gp2e-shared-data}
            - name: dshm
              emptyDir: {medium: Memory, sizeLimit: 8Gi}
