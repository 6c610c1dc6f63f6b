"""The BC trainer on a small fixed synthetic data set: learning, reproducibility, checkpoints, presets."""

from __future__ import annotations

import dataclasses
import math
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from common.checkpoint import policy_from_checkpoint
from common.data.source import BatchSource, InMemoryBatchSource
from common.policy import GP2EConfig, PolicyConfig
from learner.trainer import Trainer, TrainerConfig

POINTS, STATE_DIM, ACTION_DIM = 24, 6, 4
EPISODES, STEPS_PER_EPISODE = 20, 10
PRESETS = Path(__file__).resolve().parents[1] / "configs" / "methods"
SMALL_GP2E = PolicyConfig(backbone="gp2e", gp2e=GP2EConfig(key_dim=16, value_dim=16, fourier_frequencies=8))
CHECKPOINT_KEYS = {
    "format",
    "model",
    "optimizer",
    "step",
    "stage",
    "batch_size",
    "updates_per_round",
    "seed",
    "trainer_config",
    "policy_config",
    "state_dim",
    "action_low",
    "action_high",
    "rng",
    "metadata",
}


pytestmark = pytest.mark.usefixtures("single_thread")


def synthetic_arrays(seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Actions that depend on both the state and the cloud (the mean height of its red points)."""
    rng = np.random.default_rng(seed)
    samples = EPISODES * STEPS_PER_EPISODE
    xyz = rng.normal(scale=0.3, size=(samples, POINTS, 3)).astype(np.float32)
    rgb = rng.random((samples, POINTS, 3)).astype(np.float32)
    state = rng.normal(size=(samples, STATE_DIM)).astype(np.float32)
    red_height = (xyz[..., 2] * (rgb[..., 0] > 0.5)).mean(axis=1, keepdims=True)
    mixing = rng.normal(scale=0.5, size=(STATE_DIM, ACTION_DIM))
    action = np.tanh(state @ mixing + 3.0 * red_height).astype(np.float32)
    arrays = {"xyz": xyz, "rgb": rgb, "state": state, "action": action}
    return arrays, np.repeat(np.arange(EPISODES), STEPS_PER_EPISODE)


@pytest.fixture(scope="module")
def source() -> InMemoryBatchSource:
    arrays, episode_ids = synthetic_arrays()
    return InMemoryBatchSource(arrays, episode_ids, seed=5, val_fraction=0.2)


def small_config(**overrides) -> TrainerConfig:
    """Small rounds; the process-wide allocator setting stays off in the shared test process."""
    defaults = {
        "batch_size": 16,
        "updates_per_round": 3,
        "validation_batch_size": 32,
        "keep_host_memory": False,
    }
    return TrainerConfig(**{**defaults, **overrides})


def assert_same_training_state(a: Trainer, b: Trainer) -> None:
    for (name, x), (_, y) in zip(a.policy.state_dict().items(), b.policy.state_dict().items(), strict=True):
        assert torch.equal(x, y), name
    state_a, state_b = a.optimizer.state_dict()["state"], b.optimizer.state_dict()["state"]
    assert state_a.keys() == state_b.keys()
    for key in state_a:
        for field in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(state_a[key][field], state_b[key][field]), (key, field)
    assert (a.step, a.stage, a.batch_size, a.updates_per_round) == (
        b.step,
        b.stage,
        b.batch_size,
        b.updates_per_round,
    )


def test_source_splits_by_episode_and_is_deterministic_in_step(source):
    assert isinstance(source, BatchSource)
    episode_ids = np.repeat(np.arange(EPISODES), STEPS_PER_EPISODE)
    assert len(source.validation_episodes) == 4
    train_episodes = set(episode_ids[source.train_indices])
    assert train_episodes.isdisjoint(source.validation_episodes)
    assert len(train_episodes) + len(source.validation_episodes) == EPISODES

    first, again, other = source.train_batch(8, 3), source.train_batch(8, 3), source.train_batch(8, 4)
    assert all(np.array_equal(first[key], again[key]) for key in first)
    assert not np.array_equal(first["state"], other["state"])
    assert first["xyz"].shape == (8, POINTS, 3) and first["action"].dtype == np.float32
    train_states = {row.tobytes() for row in source.arrays["state"][source.train_indices]}
    assert all(row.tobytes() in train_states for row in first["state"])

    validation = list(source.validation_batches(7))
    assert [len(b["action"]) for b in validation] == [7] * 5 + [5]
    held_out = np.concatenate([b["state"] for b in validation])
    np.testing.assert_array_equal(held_out, source.arrays["state"][source.validation_indices])


@pytest.mark.parametrize("policy_config", [PolicyConfig(), SMALL_GP2E])
def test_training_drives_the_loss_down(source, policy_config):
    trainer = Trainer(small_config(batch_size=32, updates_per_round=50), policy_config, source, seed=1)
    initial = trainer.validation_loss()
    rounds = [trainer.train_round() for _ in range(4)]
    assert rounds[-1].step == 200
    assert rounds[-1].train_loss < rounds[0].train_loss / 5
    assert rounds[-1].validation_loss < 0.8 * initial  # it generalises to held-out episodes, if modestly
    assert rounds[-1].samples_per_second > 0


def test_bfloat16_autocast_round_trains(source):
    trainer = Trainer(small_config(amp=True), SMALL_GP2E, source, seed=0)
    before = trainer.policy.head.mlp[-1].weight.clone()
    stats = trainer.train_round()
    assert math.isfinite(stats.train_loss) and math.isfinite(stats.validation_loss)
    assert trainer.policy.head.mlp[-1].weight.dtype == torch.float32
    assert trainer.precision == "bf16"
    assert Trainer(small_config(amp=False), SMALL_GP2E, source).precision == "fp32"
    assert not torch.equal(trainer.policy.head.mlp[-1].weight, before)


def test_validation_loss_is_the_mse_over_held_out_episodes(source):
    trainer = Trainer(small_config(), PolicyConfig(), source, seed=0)
    held_out = {
        key: torch.from_numpy(value[source.validation_indices]) for key, value in source.arrays.items()
    }
    expected = torch.mean((trainer.policy.act(held_out) - held_out["action"]) ** 2).item()
    assert trainer.validation_loss() == pytest.approx(expected, rel=1e-5)


def test_same_seed_same_weights_and_another_seed_differs(source):
    a, b, c = (Trainer(small_config(), SMALL_GP2E, source, seed=seed) for seed in (3, 3, 4))
    assert torch.utils.deterministic.fill_uninitialized_memory is False  # costly, and not needed for this
    for trainer in (a, b, c):
        trainer.train_round()
    assert_same_training_state(a, b)
    assert not torch.equal(a.policy.head.mlp[0].weight, c.policy.head.mlp[0].weight)


@pytest.mark.parametrize("policy_config", [PolicyConfig(), SMALL_GP2E])
def test_resume_matches_an_uninterrupted_run_across_the_stage_switch(source, tmp_path, policy_config):
    def switch(trainer: Trainer) -> None:
        trainer.set_stage(2, batch_size=12, updates_per_round=2, reset_optimizer=False)

    uninterrupted = Trainer(small_config(), policy_config, source, seed=7)
    uninterrupted.train_round()
    switch(uninterrupted)
    uninterrupted.train_round()
    uninterrupted.train_round()

    interrupted = Trainer(small_config(), policy_config, source, seed=7)
    interrupted.train_round()
    interrupted.save(tmp_path / "stage_one.pt")
    resumed = Trainer.load(tmp_path / "stage_one.pt", source)
    switch(resumed)
    resumed.train_round()
    resumed.save(tmp_path / "stage_two.pt")
    del resumed
    resumed = Trainer.load(tmp_path / "stage_two.pt", source)
    assert (resumed.stage, resumed.batch_size, resumed.updates_per_round) == (2, 12, 2)
    resumed.train_round()
    assert_same_training_state(uninterrupted, resumed)


def test_checkpoint_is_atomic_plain_and_restores_outputs(source, tmp_path):
    trainer = Trainer(small_config(), SMALL_GP2E, source, seed=2)
    trainer.train_round()
    path = trainer.save(tmp_path / "run" / "latest.pt")
    assert sorted(p.name for p in path.parent.iterdir()) == ["latest.pt"]  # no temporary file left behind

    payload = torch.load(path, weights_only=True)
    assert set(payload) == CHECKPOINT_KEYS
    assert payload["step"] == 3 and payload["policy_config"]["backbone"] == "gp2e"
    assert set(payload["rng"]) >= {"torch", "numpy", "python"}

    batch = {key: torch.from_numpy(value) for key, value in source.train_batch(5, 99).items()}
    expected = trainer.policy.act(batch)
    torch.testing.assert_close(policy_from_checkpoint(path).act(batch), expected, rtol=0, atol=0)
    torch.testing.assert_close(Trainer.load(path, source).policy.act(batch), expected, rtol=0, atol=0)


def test_load_restores_the_random_generators(source, tmp_path):
    trainer = Trainer(small_config(), PolicyConfig(), source, seed=0)
    torch.rand(5), np.random.rand(5), random.random()  # the run's generators have moved on since seeding
    trainer.save(tmp_path / "c.pt")
    expected = (torch.rand(3), np.random.rand(3), random.random())
    Trainer.load(tmp_path / "c.pt", source)
    restored = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(restored[0], expected[0])
    np.testing.assert_array_equal(restored[1], expected[1])
    assert restored[2] == expected[2]


def test_stage_switch_keeps_or_resets_the_optimizer(source, tmp_path):
    trainer = Trainer(small_config(), PolicyConfig(), source, seed=0)
    trainer.train_round()
    trainer.save(tmp_path / "best.pt")
    trainer.train_round()
    best_weights = torch.load(tmp_path / "best.pt", weights_only=True)["model"]

    trainer.load_weights(tmp_path / "best.pt")
    assert trainer.step == 6, "reloading the best weights must not rewind the run"
    assert all(torch.equal(best_weights[k], v) for k, v in trainer.policy.state_dict().items())
    trainer.set_stage(2, batch_size=12, updates_per_round=2, reset_optimizer=False)
    assert len(trainer.optimizer.state) > 0
    trainer.set_stage(2, batch_size=12, updates_per_round=2, reset_optimizer=True)
    assert len(trainer.optimizer.state) == 0
    stats = trainer.train_round()
    assert (stats.stage, stats.batch_size, stats.updates, stats.step) == (2, 12, 2, 8)


def test_load_refuses_a_source_of_another_state_size(source, tmp_path):
    trainer = Trainer(small_config(), PolicyConfig(), source, seed=0)
    trainer.save(tmp_path / "c.pt")
    arrays, episode_ids = synthetic_arrays()
    arrays["state"] = arrays["state"][:, :3]
    with pytest.raises(ValueError, match="state_dim"):
        Trainer.load(tmp_path / "c.pt", InMemoryBatchSource(arrays, episode_ids))


@pytest.mark.parametrize(
    ("name", "backbone", "two_stage"),
    [("I", "pointnet", False), ("II", "pointnet", True), ("III", "gp2e", False), ("IV", "gp2e", True)],
)
def test_method_presets(name, backbone, two_stage):
    from learner.config import load_run_config

    config = load_run_config([PRESETS / f"method_{name}.toml"])
    assert config.policy.backbone == backbone
    assert dataclasses.asdict(config.trainer) == dataclasses.asdict(TrainerConfig())
    assert config.policy.gp2e == GP2EConfig()
    assert config.controller.two_stage is two_stage
    assert (config.controller.batch_scale, config.controller.updates_scale) == (0.8, 0.9)
    assert config.controller.reset_optimizer is False


@pytest.mark.parametrize("damage", ["garbage", "truncated", "not a dict"])
def test_a_damaged_checkpoint_is_a_one_line_user_error(source, tmp_path, damage, capsys):
    from common.checkpoint import CheckpointError, load_checkpoint
    from common.cli import run_cli
    from evaluator import main as evaluator_main

    path = tmp_path / "c.pt"
    if damage == "garbage":
        path.write_bytes(b"\x00not a checkpoint" * 10)
    elif damage == "truncated":
        Trainer(small_config(), PolicyConfig(backbone="pointnet"), source, seed=0).save(path)
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:
        torch.save([1, 2, 3], path)
    with pytest.raises(CheckpointError, match="c.pt"):
        load_checkpoint(path)
    assert run_cli(evaluator_main.main, ["--checkpoint", str(path)]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: ") and len(error.strip().splitlines()) == 1 and str(path) in error


def test_the_weight_average_follows_its_ramped_decay_and_is_what_the_checkpoint_deploys(source, tmp_path):
    trainer = Trainer(small_config(ema_decay=0.9, updates_per_round=1), SMALL_GP2E, source, seed=3)
    initial = {name: value.clone() for name, value in trainer.policy.named_parameters()}
    trainer.train_round()  # step 0's decay is min(0.9, 1 / 10)
    for name, value in trainer.averaged.named_parameters():
        expected = 0.1 * initial[name] + 0.9 * dict(trainer.policy.named_parameters())[name]
        torch.testing.assert_close(value, expected, rtol=1e-6, atol=1e-6)
    trainer.train_round()
    assert not torch.equal(trainer.averaged.head.mlp[0].weight, trainer.policy.head.mlp[0].weight)

    path = trainer.save(tmp_path / "c.pt")
    payload = torch.load(path, weights_only=True)
    assert set(payload) == CHECKPOINT_KEYS | {"training_model"}
    batch = {key: torch.from_numpy(value) for key, value in source.train_batch(5, 99).items()}
    deployed = policy_from_checkpoint(path).act(batch)
    torch.testing.assert_close(deployed, trainer.averaged.act(batch), rtol=0, atol=0)
    assert not torch.equal(deployed, trainer.policy.act(batch))
    validation_loss = trainer.validation_loss()
    with torch.no_grad():
        errors = [torch.square(trainer.averaged(trainer.to_device(part)) - torch.from_numpy(part["action"]))
                  for part in source.validation_batches(1000)]
    # summed in float64 here: a float32 mean was 5.6e-6 off on one CPU, where the average and the trained
    # weights give losses 9e-5 apart
    assert validation_loss == pytest.approx(torch.cat(errors).double().mean().item(), rel=2e-5)


def test_a_run_with_the_weight_average_resumes_and_reloads_exactly(source, tmp_path):
    config = small_config(ema_decay=0.95)
    uninterrupted = Trainer(config, PolicyConfig(), source, seed=4)
    uninterrupted.train_round()
    uninterrupted.save(tmp_path / "best.pt")
    uninterrupted.train_round()
    uninterrupted.save(tmp_path / "later.pt")
    uninterrupted.train_round()

    resumed = Trainer.load(tmp_path / "later.pt", source)
    resumed.train_round()
    assert_same_training_state(uninterrupted, resumed)
    for (name, x), (_, y) in zip(uninterrupted.averaged.state_dict().items(),
                                 resumed.averaged.state_dict().items(), strict=True):
        assert torch.equal(x, y), name

    best = torch.load(tmp_path / "best.pt", weights_only=True)
    resumed.load_weights(tmp_path / "best.pt")
    assert all(torch.equal(best["model"][k], v) for k, v in resumed.averaged.state_dict().items())
    assert all(torch.equal(best["training_model"][k], v) for k, v in resumed.policy.state_dict().items())
    with pytest.raises(ValueError, match="ema_decay"):
        small_config(ema_decay=1.0)


@pytest.mark.parametrize("edit", ["unknown policy key", "weights of another head"])
def test_a_checkpoint_whose_policy_cannot_be_built_is_refused_before_any_actor_starts(source, tmp_path, edit,
                                                                                     capsys, monkeypatch):
    """evaluator.main builds the policy in its driver: one line naming the file, and Ray never starts."""
    from actors import ray_work
    from common.checkpoint import CheckpointError, policy_from_checkpoint
    from common.cli import run_cli
    from evaluator import main as evaluator_main

    def no_ray(*_args, **_kwargs):
        raise AssertionError("Ray was started for a checkpoint that cannot be evaluated")

    monkeypatch.setattr(ray_work, "connect_ray", no_ray)

    path = tmp_path / "c.pt"
    Trainer(small_config(), PolicyConfig(backbone="pointnet"), source, seed=0).save(path)
    payload = torch.load(path, weights_only=True)
    if edit == "unknown policy key":
        payload["policy_config"]["bogus"] = 1
    else:
        payload["policy_config"]["action_chunk"] = 3
    torch.save(payload, path)
    expected = "policy config cannot be built" if edit == "unknown policy key" else "weights do not fit"
    with pytest.raises(CheckpointError, match=expected):
        policy_from_checkpoint(path)
    assert run_cli(evaluator_main.main, ["--checkpoint", str(path), "--task", "PickCube-v0"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: ") and len(error.strip().splitlines()) == 1 and expected in error
