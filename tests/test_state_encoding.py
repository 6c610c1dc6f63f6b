"""The policy's state encoder and the training options around it: standardisation buffers that travel
with the weights, the qvel option, the gripper loss weight, the learning-rate schedule, and loading
checkpoints from before the encoder existed."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch

from common.checkpoint import STATE_ENCODER_KEYS, load_checkpoint, policy_from_checkpoint, state_dict_to_numpy
from common.config import ConfigError, from_dict
from common.data.source import InMemoryBatchSource
from common.policy import PolicyConfig, StateEncoder, build_policy
from learner.trainer import Trainer, TrainerConfig, bf16_is_fast

POINTS, STATE_DIM, ACTION_DIM = 8, 6, 3
QVEL_DIMS = (2, 3)
GRIPPER_DIMS = (2,)


pytestmark = pytest.mark.usefixtures("single_thread")


def make_source(seed: int = 0, **dims) -> InMemoryBatchSource:
    """States with very different scales per dimension, as joint angles next to a goal offset."""
    rng = np.random.default_rng(seed)
    samples = 12 * 10
    scale = np.array([2.0, 0.05, 1.0, 3.0, 0.1, 10.0], dtype=np.float32)
    arrays = {
        "xyz": rng.normal(scale=0.3, size=(samples, POINTS, 3)).astype(np.float32),
        "rgb": rng.random((samples, POINTS, 3)).astype(np.float32),
        "state": (rng.normal(size=(samples, STATE_DIM)) * scale + 5.0).astype(np.float32),
        "action": rng.uniform(-0.9, 0.9, (samples, ACTION_DIM)).astype(np.float32),
    }
    return InMemoryBatchSource(arrays, np.repeat(np.arange(12), 10), seed=seed, val_fraction=0.2, **dims)


def trainer_config(**overrides) -> TrainerConfig:
    defaults = {"batch_size": 8, "updates_per_round": 2, "validation_batch_size": 16,
                "keep_host_memory": False, "amp": False}
    return TrainerConfig(**{**defaults, **overrides})


def test_encoder_standardises_with_the_training_split_statistics():
    source = make_source(qvel_dims=QVEL_DIMS)
    trainer = Trainer(trainer_config(), PolicyConfig(), source)
    encoder = trainer.policy.state_encoder
    state = source.arrays["state"][source.train_indices]
    np.testing.assert_allclose(encoder.mean.numpy(), state.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(encoder.std.numpy(), state.std(axis=0), rtol=1e-4)
    encoded = encoder(torch.from_numpy(state)).numpy()
    np.testing.assert_allclose(encoded.mean(axis=0), 0.0, atol=1e-4)
    np.testing.assert_allclose(encoded.std(axis=0), 1.0, atol=1e-3)


def test_constant_dimension_is_centred_not_blown_up():
    encoder = StateEncoder(2, standardize=True, qvel="keep", qvel_dropout=0.0)
    encoder.fit([1.0, 3.0], [0.5, 0.0], ())
    out = encoder(torch.tensor([[2.0, 3.0 + 1e-6]]))
    assert out[0, 0].item() == pytest.approx(2.0)
    assert abs(out[0, 1].item()) < 1e-5


def test_qvel_drop_hides_exactly_the_qvel_dimensions():
    encoder = StateEncoder(STATE_DIM, standardize=False, qvel="drop", qvel_dropout=0.0)
    encoder.fit(np.zeros(STATE_DIM), np.ones(STATE_DIM), QVEL_DIMS)
    state = torch.arange(1.0, STATE_DIM + 1).repeat(4, 1)
    out = encoder(state)
    assert torch.all(out[:, list(QVEL_DIMS)] == 0)
    kept = [d for d in range(STATE_DIM) if d not in QVEL_DIMS]
    assert torch.equal(out[:, kept], state[:, kept])


def test_qvel_dropout_hides_whole_samples_in_training_only():
    torch.manual_seed(0)
    encoder = StateEncoder(STATE_DIM, standardize=False, qvel="dropout", qvel_dropout=0.5)
    encoder.fit(np.zeros(STATE_DIM), np.ones(STATE_DIM), QVEL_DIMS)
    state = torch.ones(400, STATE_DIM)
    out = encoder.train()(state)
    hidden = out[:, QVEL_DIMS[0]] == 0
    assert torch.equal(hidden, out[:, QVEL_DIMS[1]] == 0)  # per sample, both qvel dims together
    assert 0.35 < hidden.float().mean().item() < 0.65
    assert torch.all(out[:, 0] == 1)
    assert torch.equal(encoder.eval()(state), state)


def test_qvel_option_needs_known_qvel_dimensions():
    with pytest.raises(ValueError, match="policy.qvel=keep"):
        Trainer(trainer_config(), PolicyConfig(qvel="drop"), make_source())
    with pytest.raises(ConfigError, match="qvel"):
        from_dict(PolicyConfig, {"qvel": "sometimes"})


def test_buffers_travel_to_checkpoints_and_env_actors(tmp_path):
    source = make_source(qvel_dims=QVEL_DIMS)
    trainer = Trainer(trainer_config(), PolicyConfig(backbone="gp2e", qvel="drop"), source)
    trainer.train_round()
    path = trainer.save(tmp_path / "c.pt")
    batch = {key: torch.from_numpy(value[:5]) for key, value in source.arrays.items() if key != "action"}
    expected = trainer.policy.eval()(batch)

    loaded = policy_from_checkpoint(path)
    assert torch.equal(loaded.state_encoder.std, trainer.policy.state_encoder.std)
    assert torch.equal(loaded(batch), expected)

    # What an env actor does: build from the spec alone, then take the numpy weights it is sent.
    weights = state_dict_to_numpy(trainer.policy.state_dict())
    assert set(STATE_ENCODER_KEYS) <= set(weights)
    actor_policy = build_policy(trainer.policy_config, source.state_dim, source.action_low,
                                source.action_high)
    actor_policy.load_state_dict({name: torch.as_tensor(np.array(w)) for name, w in weights.items()})
    assert torch.equal(actor_policy.eval()(batch), expected)
    assert not torch.equal(actor_policy.state_encoder.mean, torch.zeros(STATE_DIM))


def test_checkpoint_without_encoder_loads_as_the_raw_state_policy_it_was(tmp_path, caplog):
    source = make_source(qvel_dims=QVEL_DIMS)
    trainer = Trainer(trainer_config(), PolicyConfig(qvel="drop"), source)
    payload = trainer.checkpoint()
    for key in STATE_ENCODER_KEYS:
        del payload["model"][key]
    for key in ("state_standardize", "qvel", "qvel_dropout"):
        del payload["policy_config"][key]
    old = tmp_path / "old.pt"
    torch.save(payload, old)

    with caplog.at_level(logging.WARNING):
        loaded = load_checkpoint(old)
    assert "predates the policy's state encoder" in caplog.text
    assert loaded["policy_config"]["qvel"] == "keep" and loaded["policy_config"]["state_standardize"] is False
    policy = policy_from_checkpoint(old)
    state = torch.from_numpy(source.arrays["state"][:3])
    assert torch.equal(policy.state_encoder(state), state)
    resumed = Trainer.load(old, source)
    assert resumed.policy_config.qvel == "keep"
    resumed.train_round()


def test_gripper_weight_is_normalised_and_needs_a_gripper():
    source = make_source(gripper_dims=GRIPPER_DIMS)
    trainer = Trainer(trainer_config(gripper_loss_weight=0.2), PolicyConfig(), source)
    weights = trainer.loss_weights
    assert weights.mean().item() == pytest.approx(1.0)
    assert weights[2].item() == pytest.approx(0.2 * weights[0].item())
    batch = trainer.to_device(source.train_batch(8, 0))
    with torch.no_grad():
        error = torch.square(trainer.policy(batch) - batch["action"])
    expected = (error * weights).mean()
    assert trainer.update(batch).item() == pytest.approx(expected.item(), rel=1e-5)
    assert Trainer(trainer_config(), PolicyConfig(), source).loss_weights is None
    with pytest.raises(ValueError, match="gripper"):
        Trainer(trainer_config(gripper_loss_weight=0.5), PolicyConfig(), make_source())


def test_cosine_schedule_is_a_function_of_the_step():
    trainer = Trainer(trainer_config(lr=1e-3, lr_schedule="cosine", lr_decay_steps=10, lr_min_fraction=0.1),
                      PolicyConfig(), make_source())
    assert trainer.learning_rate(0) == pytest.approx(1e-3)
    assert trainer.learning_rate(5) == pytest.approx(1e-4 + 0.9e-3 * 0.5)
    assert trainer.learning_rate(10) == pytest.approx(1e-4)
    assert trainer.learning_rate(50) == pytest.approx(1e-4)
    trainer.train_round()
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(trainer.learning_rate(1))
    assert math.isclose(Trainer(trainer_config(), PolicyConfig(), make_source()).learning_rate(10**6), 3e-4)


def test_amp_auto_follows_the_hardware():
    trainer = Trainer(trainer_config(amp="auto"), PolicyConfig(), make_source())
    assert trainer.amp is bf16_is_fast(torch.device("cpu"))
    assert Trainer(trainer_config(amp=False), PolicyConfig(), make_source()).amp is False
    with pytest.raises(ConfigError, match="amp"):
        from_dict(TrainerConfig, {"amp": "sometimes"})


def test_position_bias_scale_and_its_own_learning_rate():
    from common.policy import GP2EConfig

    gp2e = GP2EConfig(position_bias_init_std=0.5, position_bias_lr_scale=10)
    config = PolicyConfig(backbone="gp2e", gp2e=gp2e)
    trainer = Trainer(trainer_config(lr=1e-3), config, make_source())
    bias = trainer.policy.backbone.position_bias
    amplitudes = torch.cat([bias.cos_amplitude.flatten(), bias.sin_amplitude.flatten()])
    assert 0.25 < amplitudes.std().item() < 0.9
    groups = trainer.optimizer.param_groups
    assert [group["lr"] for group in groups] == pytest.approx([1e-3, 1e-2])
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in bias.parameters()}
    before = bias.cos_amplitude.detach().clone()
    trainer.train_round()
    assert not torch.equal(before, bias.cos_amplitude)
    default = Trainer(trainer_config(), PolicyConfig(backbone="gp2e"), make_source())
    assert len(default.optimizer.param_groups) == 1
