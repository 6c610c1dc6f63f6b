"""Bad run-config values are refused when the config loads, naming the key, before anything is made.

Each value here was accepted before and then crashed the run later (a traceback at the stage switch,
at torch.set_num_threads, at the metrics server) or silently did something else.
"""

from pathlib import Path

import pytest

from common.config import ConfigError, to_dict
from learner.config import cluster_misfits, load_run_config, unreachable_decisions


@pytest.mark.parametrize("override, key", [
    ("controller.batch_scale=nan", "controller.batch_scale"),
    ("controller.noise_z=inf", "controller.noise_z"),
    ("trainer.lr=nan", "trainer.lr"),
    ("policy.gp2e.fourier_init_scale=-1", "fourier_init_scale"),
    ("eval.actor_num_cpus=-1", "actor_num_cpus"),
    ("eval.actor_num_gpus=nan", "eval.actor_num_gpus"),
    ("eval.max_episode_steps=0", "max_episode_steps"),
    ("eval.seed_base=-1", "seed_base"),
    ("metrics.port=70000", "port"),
    ("metrics.host=''", "host"),
    ("data.max_resident_transitions=0", "max_resident_transitions"),
    ("data.split_seed=-1", "split_seed"),
    ("run.torch_threads=-1", "torch_threads"),
    ("run.seed=-1", "seed"),
    ("data_parallel.workers=0", "workers"),
    ("data_parallel.cpus_per_worker=nan", "cpus_per_worker"),
    ("data_parallel.workers=65", "trainer.batch_size"),
])
def test_bad_value_is_refused_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=key):
        load_run_config([], [override])


def test_the_defaults_and_the_edges_still_load():
    config = load_run_config([], ["metrics.port=0", "eval.actor_num_gpus=0.5", "run.torch_threads=0"])
    assert config.metrics.port == 0 and config.eval.actor_num_gpus == 0.5


def test_a_config_file_that_is_not_utf8_is_refused_naming_it(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes('[run]\nname = "caf\xe9"\n'.encode("latin-1"))
    with pytest.raises(ConfigError, match="latin1.toml is not UTF-8"):
        load_run_config([path])


def test_the_written_out_quickstart_is_the_default_run():
    """configs/quickstart.toml says what a bare ``python -m learner.main`` runs; a default changed in the
    code alone would make it lie."""
    written = load_run_config([Path(__file__).resolve().parents[1] / "configs" / "quickstart.toml"])
    assert to_dict(written) == to_dict(load_run_config([]))


CONFIGS = Path(__file__).resolve().parents[1] / "configs"
CANARY_IV = [CONFIGS / "results" / "canary_learn.toml", CONFIGS / "methods" / "method_IV.toml",
             CONFIGS / "results" / "canary_cpu_trainer.toml"]


def test_a_cadence_too_sparse_to_decide_is_named_with_its_keys():
    """The canary recipe before issue 44: a version every 2,000 steps, so only budgets could end a stage."""
    lines = unreachable_decisions(load_run_config(CANARY_IV))
    assert len(lines) == 2
    assert lines[0].startswith("no plateau or drop can end stage 1 before its budget: a version every "
                               "2,000 steps")
    assert "2 evaluations before controller.stage_one_max_steps = 5,600" in lines[0]
    assert "the trend rule needs 5 (controller.window, controller.min_evals)" in lines[0]
    assert "controller.stage_two_max_steps = 2,400" in lines[1]
    peak = unreachable_decisions(load_run_config(CANARY_IV, ["controller.rule=peak"]))
    assert "controller.patience, controller.drop_k, controller.min_evals" in peak[0]


def test_the_shipped_decision_configs_can_decide():
    assert unreachable_decisions(load_run_config([])) == []
    decide = load_run_config([*CANARY_IV, CONFIGS / "results" / "canary_decide.toml"])
    late = unreachable_decisions(decide)  # seed 0 switched at step 5,200: its stage two could not decide
    assert late == ["stage two can end by a plateau or drop only after a switch before step 5,120: a later "
                    "switch leaves fewer than the 8 evaluations the trend rule needs (controller.window, "
                    "controller.min_evals) before run.max_steps = 8,000, and stage two ends there; raise "
                    "run.max_steps or evaluate more often"]
    assert unreachable_decisions(load_run_config([*CANARY_IV, CONFIGS / "results" / "canary_decide.toml"],
                                                 ["run.max_steps=8500"])) == []
    forced = load_run_config(CANARY_IV, ["controller.force_switch_at_eval=1", "controller.two_stage=false"])
    assert unreachable_decisions(forced) == []


def test_stage_limits_are_the_budgets_as_run_steps_capped_by_max_steps():
    config = load_run_config([], ["run.max_steps=5000", "controller.stage_one_max_steps=2000",
                                  "controller.stage_two_max_steps=1000"])
    assert config.stage_step_limit(1) == config.stage_one_step_limit() == 2000
    assert config.stage_step_limit(2, stage_two_start=2400) == 3400
    assert config.stage_step_limit(2, stage_two_start=4500) == 5000  # run.max_steps caps it
    config.controller.stage_two_max_steps = None
    assert config.stage_step_limit(2, stage_two_start=2400) == 5000
    assert config.controller.stage_end_step(2, 2400) is None


def test_a_request_no_node_can_hold_is_named_with_its_keys():
    two_cpus = [{"CPU": 2.0}]
    assert cluster_misfits(load_run_config(), two_cpus) == []
    (line,) = cluster_misfits(load_run_config([], ["eval.actor_num_cpus=3"]), two_cpus)
    assert line == ("no node can hold an env actor: eval.actor_num_cpus = 3 and eval.actor_num_gpus = 0, and "
                    "the largest node has 2 CPUs and 0 GPUs")
    gpu_node = [{"CPU": 2}, {"CPU": 1, "GPU": 1}]
    assert cluster_misfits(load_run_config([], ["eval.actor_num_gpus=0.5"]), gpu_node) == []
    (line,) = cluster_misfits(load_run_config([], ["data_parallel.workers=4"]), two_cpus)
    assert "data_parallel.workers = 4 x data_parallel.cpus_per_worker = 1 CPUs, and the cluster has 2" in line
    with pytest.raises(ConfigError, match="ray: num_cpus must be at least 1"):
        load_run_config([], ["ray.num_cpus=0"])
