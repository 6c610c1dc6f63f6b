"""Deployment files: cluster launcher and KubeRay manifests, Prometheus config, Grafana dashboards.

Checked against what reads them where that can run here (Ray's own schema and validator, promtool,
the run config loader, the metrics module), and for the fields a cluster needs where it cannot.
"""

import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
KUBERAY = DEPLOY / "cluster" / "kuberay"
DASHBOARDS = DEPLOY / "grafana" / "dashboards"
PROMTOOL = shutil.which("promtool")
PROMQL_WORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "offset", "bool", "and", "or",
                "unless"}
SUFFIXES = {"counter": ("_total",), "histogram": ("_bucket", "_count", "_sum"), "gauge": ("",)}


def load_file_module(path: Path):
    spec = importlib.util.spec_from_file_location(f"deploy_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def kuberay_documents() -> dict[str, dict]:
    documents = {}
    for path in sorted(KUBERAY.glob("*.yaml")):
        for document in yaml.safe_load_all(path.read_text()):
            documents[f"{document['kind']}/{document['metadata']['name']}"] = document
    return documents


def ray_cluster() -> dict:
    return kuberay_documents()["RayCluster/gp2e"]


# Ray cluster launcher


def test_cluster_launcher_yaml_validates_against_rays_schema():
    import jsonschema
    import ray
    from ray.autoscaler._private.util import prepare_config, validate_config

    schema = json.loads((Path(ray.__file__).parent / "autoscaler" / "ray-schema.json").read_text())
    config = yaml.safe_load((DEPLOY / "cluster" / "ray-cluster.yaml").read_text())
    jsonschema.validate(config, schema)
    validate_config(prepare_config(config))

    assert config["auth_mode"] == "token"
    node_types = config["available_node_types"]
    assert node_types[config["head_node_type"]]["resources"] == {"CPU": 0, "GPU": 0}
    workers = [node for name, node in node_types.items() if name != config["head_node_type"]]
    assert any(node["resources"].get("GPU", 0) >= 1 for node in workers), "no GPU env-actor node type"
    assert any("GPU" not in node["resources"] and node["resources"]["CPU"] > 0 for node in workers)
    head_start = " ".join(config["head_start_ray_commands"])
    assert "--dashboard-host=127.0.0.1" in head_start and "deploy/prometheus/render.py" in head_start
    assert "127.0.0.1:9090" in head_start


def test_prometheus_keeps_its_database_off_the_shared_file_system():
    """Prometheus does not support NFS; the launcher mounts the share at /data in the container."""
    config = yaml.safe_load((DEPLOY / "cluster" / "ray-cluster.yaml").read_text())
    options = config["docker"]["run_options"]
    volumes = [option.split()[1] for option in options if option.startswith("--volume")]
    shared = [path for volume in volumes for path in volume.split(":")]
    assert "/data" in shared
    readme = (DEPLOY / "README.md").read_text()
    paths = re.findall(r"--storage\.tsdb\.path=(\S+)", " ".join(config["head_start_ray_commands"]) + readme)
    assert paths and all(not path.startswith(tuple(shared)) for path in paths), paths


def test_ray_and_grafana_sdk_are_pinned_to_one_version_everywhere():
    """The manifests' rayVersion, the package's requirement and the constraints name one Ray (the cluster
    YAML's auth_mode needs 2.61; Ray 2.58's schema rejects it)."""
    import tomllib

    requirements = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    pins = dict(line.split("==", 1) for line in (DEPLOY / "constraints.txt").read_text().splitlines()
                if "==" in line and not line.startswith("#"))
    ray_requirement = next(r for r in requirements if r.startswith("ray["))
    ray_version = ray_requirement.split("==", 1)[1]
    assert ray_version == pins["ray"] == "2.61.0"
    grafana = next(r for r in requirements if r.startswith("grafana-foundation-sdk"))
    assert grafana.split("==", 1)[1] == pins["grafana_foundation_sdk"]
    documents = kuberay_documents()
    assert documents["RayCluster/gp2e"]["spec"]["rayVersion"] == ray_version
    rayjobs = [d for d in documents.values() if d["kind"] == "RayJob"]
    assert rayjobs and all(str(d["spec"]["rayClusterSpec"]["rayVersion"]) == ray_version for d in rayjobs)


def test_raycluster_has_head_cpu_and_gpu_worker_groups_and_token_auth():
    cluster = ray_cluster()
    assert cluster["apiVersion"] == "ray.io/v1" and cluster["kind"] == "RayCluster"
    spec = cluster["spec"]
    assert spec["authOptions"]["mode"] == "token"
    head = spec["headGroupSpec"]
    assert head["rayStartParams"]["num-cpus"] == "0" and head["rayStartParams"]["num-gpus"] == "0"
    groups = {group["groupName"]: group for group in spec["workerGroupSpecs"]}
    assert set(groups) == {"cpu-env-actors", "gpu-env-actors"}
    gpu = groups["gpu-env-actors"]
    assert gpu["rayStartParams"]["num-gpus"] == "1"
    assert gpu["template"]["spec"]["containers"][0]["resources"]["limits"]["nvidia.com/gpu"] == 1
    cpu_container = groups["cpu-env-actors"]["template"]["spec"]["containers"][0]
    assert "nvidia.com/gpu" not in cpu_container["resources"]["limits"]
    for group in [head, *groups.values()]:
        assert group["rayStartParams"], "rayStartParams is required"
        assert all(isinstance(value, str) for value in group["rayStartParams"].values()), \
            "KubeRay needs rayStartParams values as strings"
        for container in group["template"]["spec"]["containers"]:
            assert {mount["mountPath"] for mount in container["volumeMounts"]} >= {"/data"}
            assert container["image"] == head["template"]["spec"]["containers"][0]["image"]
    for group in groups.values():
        assert 0 <= group["minReplicas"] <= group["replicas"] <= group["maxReplicas"]


def test_rayjob_runs_the_learner_on_the_same_cluster_with_a_valid_config():
    from learner.config import load_run_config

    job = kuberay_documents()["RayJob/gp2e-fill"]
    assert job["apiVersion"] == "ray.io/v1" and job["kind"] == "RayJob"
    assert job["spec"]["rayClusterSpec"] == ray_cluster()["spec"], "rayjob.yaml differs from raycluster.yaml"
    assert job["spec"]["rayClusterSpec"]["headGroupSpec"]["rayStartParams"]
    assert job["spec"]["rayClusterSpec"]["workerGroupSpecs"]
    words = shlex.split(job["spec"]["entrypoint"])
    assert words[:3] == ["python", "-m", "learner.main"]
    options = {"--config": [], "--set": []}
    for option, value in zip(words[3::2], words[4::2], strict=True):
        options[option].append(value)
    assert options["--config"], "the job names its task and method presets"
    config = load_run_config([str(REPO / path) for path in options["--config"]], options["--set"])
    assert config.env.task == "Fill-v0" and config.policy.backbone == "gp2e"
    assert config.data.shards.startswith("/data/") and config.run.out_dir.startswith("/data/")
    assert config.eval.actor_num_gpus == 1 and config.metrics.host == "0.0.0.0"
    runtime_env = yaml.safe_load(job["spec"]["runtimeEnvYAML"])
    assert runtime_env["excludes"] == runtime_env_excludes()


def runtime_env_excludes() -> list[str]:
    return yaml.safe_load((REPO / "configs/ray_runtime_env.yaml").read_text())["excludes"]


def pod_templates(cluster_spec: dict) -> list[dict]:
    groups = [cluster_spec["headGroupSpec"], *cluster_spec["workerGroupSpecs"]]
    return [group["template"] for group in groups]


def test_monitors_select_every_pod_also_of_a_rayjobs_generated_cluster_and_pods_have_shm():
    documents = kuberay_documents()
    specs = [ray_cluster()["spec"], documents["RayJob/gp2e-fill"]["spec"]["rayClusterSpec"]]
    ray_selector = documents["PodMonitor/gp2e-ray"]["spec"]["selector"]["matchLabels"]
    learner_selector = documents["PodMonitor/gp2e-learner"]["spec"]["selector"]["matchLabels"]
    assert not any(key == "ray.io/cluster" for key in {**ray_selector, **learner_selector})
    for spec in specs:
        for template in pod_templates(spec):
            assert ray_selector.items() <= template["metadata"]["labels"].items()
            mounts = {mount["mountPath"] for mount in template["spec"]["containers"][0]["volumeMounts"]}
            volumes = {volume["name"]: volume for volume in template["spec"]["volumes"]}
            assert "/dev/shm" in mounts and volumes["dshm"]["emptyDir"]["medium"] == "Memory"
        # KubeRay adds ray.io/node-type itself; the learner's monitor adds only that to the pod label.
        assert set(learner_selector) - set(ray_selector) == {"ray.io/node-type"}
    for name in ("PodMonitor/gp2e-ray", "PodMonitor/gp2e-learner"):
        assert documents[name]["metadata"]["labels"]["release"] == "kube-prometheus-stack"


def job_package_names(root: Path, excludes: list[str], include_gitignore: bool, out: Path) -> set[str]:
    """The files of the package Ray builds from ``root`` for a job (Ray's own packaging code)."""
    import zipfile

    from ray._private.runtime_env.packaging import create_package

    create_package(str(root), out, include_gitignore=include_gitignore, excludes=excludes)
    with zipfile.ZipFile(out) as package:
        return {name for name in package.namelist() if not name.endswith("/")}


def test_job_package_holds_every_project_module_and_never_the_token_or_data(tmp_path):
    tracked = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True)
    root = tmp_path / "app"
    for name in tracked.stdout.splitlines():
        if (REPO / name).is_file():
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(REPO / name, root / name)
    local = ["deploy/prometheus/ray_auth_token", "data/Fill-v0/demos/trajectory.h5", "runs/a/latest.pt",
             ".venv/lib/site.py", "common/__pycache__/x.cpython-311.pyc"]
    for name in local:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text("local")
    modules = {name for name in tracked.stdout.splitlines()
               if name.endswith((".py", ".toml")) and not name.startswith("tests/")}
    assert "common/data/shards.py" in modules
    job = kuberay_documents()["RayJob/gp2e-fill"]
    excludes = {"rayjob.yaml": yaml.safe_load(job["spec"]["runtimeEnvYAML"])["excludes"],
                "ray_runtime_env.yaml": runtime_env_excludes()}
    for source, patterns in excludes.items():
        for include_gitignore in (True, False):  # the image's /app may hold no .gitignore
            out = tmp_path / f"{source}-{include_gitignore}.zip"
            names = job_package_names(root, patterns, include_gitignore, out)
            assert modules <= names, f"{source}: {sorted(modules - names)[:5]} missing from the job package"
            assert not set(local) & names, f"{source}: {sorted(set(local) & names)} packaged"


def test_monitoring_sends_the_clusters_token_to_ray_and_scrapes_the_learner():
    documents = kuberay_documents()
    secret = ray_cluster()["spec"]["authOptions"]["secretName"]
    ray_monitor = documents["PodMonitor/gp2e-ray"]["spec"]["podMetricsEndpoints"][0]
    assert ray_monitor["authorization"] == {"type": "Bearer",
                                            "credentials": {"name": secret, "key": "auth_token"}}
    head_ports = {port["name"] for port in
                  ray_cluster()["spec"]["headGroupSpec"]["template"]["spec"]["containers"][0]["ports"]}
    learner_monitor = documents["PodMonitor/gp2e-learner"]["spec"]["podMetricsEndpoints"][0]
    assert {ray_monitor["port"], learner_monitor["port"]} <= head_ports
    claim = documents["PersistentVolumeClaim/gp2e-shared-data"]
    assert "ReadWriteMany" in claim["spec"]["accessModes"]


def test_container_recipe_builds_with_the_projects_setup_script():
    recipe = (DEPLOY / "Dockerfile").read_text()
    instructions = [line.split(maxsplit=1) for line in recipe.splitlines()
                    if line and not line.startswith("#")]
    assert instructions[0] == ["FROM", "debian:bookworm"]
    assert ["COPY", ". /app"] in instructions
    runs = [arguments for keyword, *arguments in instructions if keyword == "RUN"]
    setup_runs = [" ".join(argument) for argument in runs if "bash deploy/setup.sh" in " ".join(argument)]
    assert setup_runs and "GP2E_CUDA=$GP2E_CUDA" in setup_runs[0]  # one recipe; a build arg picks the GPU
    assert ["ARG", "GP2E_CUDA=0"] in instructions
    assert "NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics" in recipe  # CUDA, and Vulkan for SAPIEN
    assert "nvidia_icd.json" in recipe
    setup = (DEPLOY / "setup.sh").read_text()
    assert '"${GP2E_CUDA:-0}" = 1' in setup and "common.envs.prepare --cuda" in setup
    ignored = (DEPLOY / "Dockerfile.dockerignore").read_text().split()
    assert {".git", ".venv", "runs", "data"} <= set(ignored)
    assert any("deploy/venv-profile.sh /etc/profile.d/" in " ".join(argument) for argument in runs)


def test_a_login_shell_like_the_cluster_launchers_finds_the_images_venv_first():
    """Debian's /etc/profile resets PATH (the image's ENV PATH is lost, so `ray` was "not found" under
    `ray up`); the profile.d file the image installs puts the venv back in front."""
    image_env = ["PATH=/app/.venv/bin:/usr/local/bin:/usr/bin:/bin", "HOME=/root"]

    def login_path(*extra: str) -> str:
        script = "; ".join([". /etc/profile", *extra, 'echo "$PATH"'])
        return subprocess.run(["env", "-i", *image_env, "bash", "--noprofile", "--norc", "-c", script],
                              capture_output=True, text=True, check=True).stdout

    plain, fixed = login_path(), login_path(f". {DEPLOY / 'venv-profile.sh'}")
    assert not plain.startswith("/app/.venv/bin:"), "Debian's /etc/profile no longer resets PATH"
    assert fixed.startswith("/app/.venv/bin:")


def test_the_launchers_head_container_gets_the_gpu_the_learner_trains_on():
    config = yaml.safe_load((DEPLOY / "cluster" / "ray-cluster.yaml").read_text())
    assert "--gpus all" in config["docker"]["head_run_options"]
    gpu_nodes = [node for node in config["available_node_types"].values() if node["resources"].get("GPU")]
    assert all("--gpus all" in node["docker"]["worker_run_options"] for node in gpu_nodes)


# Prometheus


@pytest.fixture
def render():
    return load_file_module(DEPLOY / "prometheus" / "render.py")


@pytest.mark.skipif(PROMTOOL is None, reason="needs promtool (Debian's prometheus package)")
def test_rendered_prometheus_config_passes_promtool(render, tmp_path):
    token = tmp_path / "token"
    token.write_text("secret")
    config = tmp_path / "prometheus.yml"
    render.main(["--learner", "127.0.0.1:9400", "--learner", "127.0.0.1:9401", "--ray-temp-dir",
                 str(tmp_path / "ray"), "--token-file", str(token), "--scrape-interval", "2.5",
                 "--output", str(config)])
    result = subprocess.run([PROMTOOL, "check", "config", str(config)], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    parsed = yaml.safe_load(config.read_text())
    jobs = {job["job_name"]: job for job in parsed["scrape_configs"]}
    assert jobs["gp2e-learner"]["static_configs"][0]["targets"] == ["127.0.0.1:9400", "127.0.0.1:9401"]
    assert jobs["ray"]["authorization"] == {"type": "Bearer", "credentials_file": str(token)}
    sd_file = tmp_path / "ray" / render.SERVICE_DISCOVERY_FILE
    assert jobs["ray"]["file_sd_configs"][0]["files"] == [str(sd_file)]
    assert parsed["global"]["scrape_interval"] == "2500ms"


@pytest.mark.skipif(PROMTOOL is None, reason="needs promtool (Debian's prometheus package)")
def test_committed_prometheus_config_is_the_generators_and_passes_promtool(render, tmp_path):
    committed = DEPLOY / "prometheus" / "prometheus.yml"
    sd_file = f"{render.RAY_DEFAULT_TEMP_DIR}/{render.SERVICE_DISCOVERY_FILE}"
    assert committed.read_text() == render.render([render.DEFAULT_LEARNER], sd_file, "ray_auth_token")
    shutil.copyfile(committed, tmp_path / "prometheus.yml")
    (tmp_path / "ray_auth_token").write_text("secret")
    result = subprocess.run([PROMTOOL, "check", "config", str(tmp_path / "prometheus.yml")],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_render_without_a_token_is_one_line_and_exit_2(tmp_path):
    env = dict(os.environ, RAY_AUTH_TOKEN_PATH=str(tmp_path / "missing"))
    result = subprocess.run([sys.executable, str(DEPLOY / "prometheus" / "render.py")], capture_output=True,
                            text=True, env=env)
    assert result.returncode == 2
    assert result.stderr.strip().startswith("error: no Ray auth token")
    assert len(result.stderr.splitlines()) == 1


# Grafana


def exported_metric_names() -> set[str]:
    from common import metrics

    names = {family.name + suffix for family in metrics.REGISTRY.collect()
             for suffix in SUFFIXES[family.type]}
    for name, kind in ((metrics.ACTOR_EPISODES_NAME, "counter"),
                       (metrics.ACTOR_EPISODE_SECONDS_NAME, "histogram")):
        names |= {f"ray_{name}{suffix}" for suffix in SUFFIXES[kind]}
    return names


def rays_known_metric_names() -> set[str]:
    """Every ray_* name Ray's own dashboards query (Ray ships their definitions in its package)."""
    import ray

    panels = Path(ray.__file__).parent / "dashboard" / "modules" / "metrics" / "dashboards"
    return {name for path in panels.glob("*.py")
            for name in re.findall(r"\bray_[a-zA-Z0-9_]+", path.read_text())}


def metric_identifiers(expr: str) -> set[str]:
    """Series names a PromQL expression selects (not functions, keywords, labels or durations)."""
    text = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)
    text = re.sub(r"\{[^}]*\}", "", text)
    text = re.sub(r"\[[^\]]*\]", "", text)
    text = re.sub(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", "", text)
    names = set()
    for match in re.finditer(r"(?<![\w.])[a-zA-Z_:][a-zA-Z0-9_:]*", text):
        if match.group(0) in PROMQL_WORDS or text[match.end():].lstrip().startswith("("):
            continue
        names.add(match.group(0))
    return names


def dashboard_expressions() -> list[tuple[str, str, str]]:
    expressions = []
    for path in sorted(DASHBOARDS.glob("*.json")):
        board = json.loads(path.read_text())
        for panel in board["panels"]:
            expressions.extend((path.name, panel["title"], target["expr"])
                               for target in panel.get("targets", []))
        expressions.extend((path.name, annotation["name"], annotation["expr"])
                           for annotation in board.get("annotations", {}).get("list", []))
    return expressions


def test_metric_identifiers_reads_promql():
    assert metric_identifiers('sum by (le, task) (rate(ray_x_bucket{Name=~"a.*"}[2m])) / on() b offset 1m') \
        == {"ray_x_bucket", "b"}
    quantile = "histogram_quantile(0.9, sum(rate(gp2e_a_bucket[5m]))) or vector(0)"
    assert metric_identifiers(quantile) == {"gp2e_a_bucket"}


def test_dashboards_name_only_metrics_that_are_exported():
    expressions = dashboard_expressions()
    assert {board for board, _, _ in expressions} == {"training.json", "evaluation.json", "actors.json"}
    known_ray = rays_known_metric_names()
    exported = exported_metric_names()
    for board, title, expr in expressions:
        names = metric_identifiers(expr)
        assert names, f"{board} / {title}: no metric in {expr!r}"
        for name in names:
            if name.startswith("gp2e_") or name.startswith("ray_gp2e_"):
                assert name in exported, f"{board} / {title}: {name} is not exported by common/metrics.py"
            else:
                assert name.startswith("ray_") and name in known_ray, \
                    f"{board} / {title}: {name} is not among the metrics Ray's own dashboards use"


def test_dashboards_cover_the_evaluation_picture_and_the_actors():
    from common import metrics

    def names(board: str) -> set[str]:
        return {name for file, _, expr in dashboard_expressions() if file == board
                for name in metric_identifiers(expr)}

    assert {f"gp2e_{name}" for name in ("eval_success_rate", "eval_success_ci_low", "eval_success_ci_high",
                                       "eval_success_peak", "stage")} <= names("evaluation.json")
    assert {f"ray_{metrics.ACTOR_EPISODES_NAME}_total", "gp2e_actor_restarts_total",
            "gp2e_eval_episode_wall_seconds_bucket"} <= names("actors.json")
    assert {"gp2e_train_loss", "gp2e_validation_loss", "gp2e_samples_per_second",
            "gp2e_loader_wait_seconds_total"} <= names("training.json")


def test_dashboards_and_provisioning_agree():
    provisioning = DEPLOY / "grafana" / "provisioning"
    uid = yaml.safe_load((provisioning / "datasources" / "gp2e.yml").read_text())["datasources"][0]["uid"]
    providers = yaml.safe_load((provisioning / "dashboards" / "gp2e.yml").read_text())
    paths = {provider["name"]: provider["options"]["path"] for provider in providers["providers"]}
    assert paths["gp2e"] == "${GP2E_DASHBOARDS_DIR}"
    assert paths["ray"].endswith("session_latest/metrics/grafana/dashboards")
    uids = set()
    for path in DASHBOARDS.glob("*.json"):
        board = json.loads(path.read_text())
        uids.add(board["uid"])
        panel_ids = [panel["id"] for panel in board["panels"]]
        assert len(panel_ids) == len(set(panel_ids))
        for panel in board["panels"]:
            if panel["type"] != "row":
                assert panel["datasource"]["uid"] == uid and panel["targets"]
                assert len({target["refId"] for target in panel["targets"]}) == len(panel["targets"])
        assert any(link.get("url") == "/d/rayDefaultDashboard" for link in board["links"])
    assert len(uids) == 3


def test_committed_dashboards_are_what_the_generator_builds(tmp_path):
    builder = load_file_module(DEPLOY / "grafana" / "build_dashboards.py")
    assert builder.main(["--check"]) == 0, "run deploy/grafana/build_dashboards.py and commit the JSON"
