# Ray cluster launcher config (`ray up deploy/cluster/ray-cluster.yaml`) for the GP2E service on AWS.
#
# The head node runs the learner (`python -m learner.main`, training on its GPU) and advertises no
# CPUs or GPUs to Ray, so env actors are placed only on the worker groups: CPU nodes (rigid tasks and
# the CPU soft-body path, eval.actor_num_cpus) and GPU nodes (the soft-body simulator, one GPU per
# env actor, eval.actor_num_gpus=1). Every node runs the image built from deploy/Dockerfile.
#
# Before `ray up`:
#   0. on the machine you launch from: `pip install boto3` (Ray's AWS provider needs it; Ray does not
#      install it) and AWS credentials;
#   1. build deploy/Dockerfile with `--build-arg GP2E_CUDA=1` (the GPU image: ManiSkill2's Warp built
#      with CUDA; it runs on the CPU nodes too), push it to a registry the nodes can pull from, and put
#      its full name in docker.image below;
#   2. create a shared file system (EFS or any NFS server reachable from the nodes) holding the shards,
#      and put its address in SHARED_FS below; every node mounts it at /mnt/gp2e, seen as /data in
#      the container (shards under /data/<task>/shards, runs under /data/runs);
#   3. `ray up` ships this machine's Ray auth token (RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token) to
#      the nodes (auth_mode: token); keep it readable by you only (chmod 600).
# Then: ray exec deploy/cluster/ray-cluster.yaml 'cd /app && python -m learner.main ...' (see
# deploy/README.md, "Scaling out").
cluster_name: gp2e
auth_mode: token
max_workers: 24
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

docker:
  image: gp2e-service:latest
  container_name: gp2e
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - --volume /mnt/gp2e:/data
  # The learner trains on the head's GPU: without this its container sees none and trains on the CPU.
  head_run_options:
    - --gpus all

# Mount the shared file system on every host before its container starts (SHARED_FS: e.g. the EFS
# file system's DNS name followed by ":/").
initialization_commands:
  - sudo mkdir -p /mnt/gp2e
  - mountpoint -q /mnt/gp2e || sudo mount -t nfs4 -o nfsvers=4.1,hard,timeo=600 SHARED_FS /mnt/gp2e

available_node_types:
  head:
    # The learner trains on this node's GPU outside Ray's accounting; no env actor lands here.
    resources: {"CPU": 0, "GPU": 0}
    node_config:
      InstanceType: g5.4xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 200
  cpu_env_actors:
    # 32 env actors at eval.actor_num_cpus=1.
    min_workers: 0
    max_workers: 16
    resources: {"CPU": 32}
    node_config:
      InstanceType: c6i.8xlarge
      InstanceMarketOptions:
        MarketType: spot
  gpu_env_actors:
    # Soft-body tasks: one env actor per GPU (eval.actor_num_gpus=1, eval.actor_num_cpus=4).
    min_workers: 0
    max_workers: 8
    resources: {"CPU": 4, "GPU": 1}
    node_config:
      InstanceType: g5.xlarge
    docker:
      worker_run_options:
        - --gpus all

head_node_type: head

# The image already holds the code and its .venv (deploy/setup.sh ran at build time); nothing from
# this checkout is synced but the auth token, which `ray up` adds itself.
file_mounts: {}
rsync_exclude:
  - .git
  - .venv
  - .cache
  - runs
  - data
  - "**/__pycache__"

setup_commands: []

# Ray on 127.0.0.1 where it allows (the dashboard): reach it with `ray dashboard ray-cluster.yaml`.
# Prometheus on the head scrapes every node through Ray's service-discovery file, with the token. Its
# database stays on the head's local disk: Prometheus does not support NFS storage.
head_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; ray start --head --port=6379 --object-manager-port=8076
    --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=127.0.0.1
    --metrics-export-port=8080 --num-cpus=0 --num-gpus=0
  - >-
    cd /app && python deploy/prometheus/render.py --learner 127.0.0.1:9400 --output /tmp/prometheus.yml &&
    (nohup prometheus --config.file=/tmp/prometheus.yml --storage.tsdb.path=/var/tmp/gp2e-prometheus
    --web.listen-address=127.0.0.1:9090 > /tmp/prometheus.log 2>&1 &)

worker_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
    --metrics-export-port=8080
