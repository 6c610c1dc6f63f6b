"""Checkpoint files: written atomically, read with ``torch.load(weights_only=True)``.

A checkpoint is a dict of tensors and plain Python values only (no numpy arrays, no dataclasses), so
the restricted unpickler can read it and a checkpoint can never run code on load. Keys:

    format, model, optimizer, step, stage, batch_size, updates_per_round, seed,
    trainer_config, policy_config, state_dim, action_low, action_high, rng, metadata

``metadata`` holds plain values the driver adds, such as the env config the policy was trained for.

``model`` is the policy to deploy. A run that keeps a moving average of its weights (``trainer.ema_decay``)
deploys the average there and adds ``training_model``, the weights it trains on, for resuming.

``rng`` holds the torch (and CUDA), numpy and python generator states.

Checkpoints from before the policy had a state encoder (no ``state_encoder.*`` weights) still load: they
were trained on the raw state with qvel, so they get an identity encoder and a config that says so.
"""

from __future__ import annotations

import io
import logging
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.atomic import write_atomically
from common.contracts import PolicySpec
from common.errors import UserError
from common.policy import Policy
from common.run_files import RunFiles

CHECKPOINT_FORMAT = 1
STATE_ENCODER_KEYS = ("state_encoder.mean", "state_encoder.std", "state_encoder.qvel_mask")
logger = logging.getLogger(__name__)


def state_dict_to_numpy(state_dict: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """Weights in the form that crosses Ray cheapest (zero-copy numpy out of the object store)."""
    return {name: tensor.detach().cpu().numpy() for name, tensor in state_dict.items()}


def save_checkpoint(payload: dict[str, Any], path: str | Path) -> Path:
    """Write ``payload`` to ``path`` atomically: a reader (or a crash) sees either the previous file or
    the complete new one, never a torn write."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    write_atomically(path, buffer.getvalue())
    return path


class CheckpointError(UserError, ValueError):
    """A file that is not a checkpoint this code can read (damaged, truncated, another format)."""


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    try:
        payload = torch.load(Path(path), map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # torch raises several types for a damaged file (pickle, zip, EOF, runtime)
        raise CheckpointError(f"{path} is not a readable checkpoint ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else 'no detail'}); it is damaged or "
                              "not a checkpoint") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{path}: checkpoint format {found!r}, expected {CHECKPOINT_FORMAT}")
    if STATE_ENCODER_KEYS[0] not in payload["model"]:
        upgrade_raw_state_checkpoint(payload)
        logger.warning("%s predates the policy's state encoder: loaded with the raw state and qvel it "
                       "was trained on (policy.state_standardize = false, policy.qvel = keep)", path)
    return payload


def upgrade_raw_state_checkpoint(payload: dict[str, Any]) -> None:
    """Give a checkpoint without state-encoder weights the identity encoding it was trained with."""
    state_dim = int(payload["state_dim"])
    payload["policy_config"] = {**payload["policy_config"], "state_standardize": False, "qvel": "keep"}
    some_weight = next(iter(payload["model"].values()))
    identity = {
        "state_encoder.mean": torch.zeros(state_dim),
        "state_encoder.std": torch.ones(state_dim),
        "state_encoder.qvel_mask": torch.zeros(state_dim),
    }
    payload["model"].update({key: value.to(some_weight.device) for key, value in identity.items()})


def trained_env(payload: dict[str, Any], path: str | Path) -> dict[str, Any] | None:
    """The env config (plain data) a checkpoint was trained on: recorded in the checkpoint, else, for a
    checkpoint from before env metadata, the config of the run directory it sits in (as ``best.pt`` or
    under ``checkpoints/``); None where neither says."""
    recorded = payload.get("metadata", {}).get("env")
    if recorded is not None:
        return dict(recorded)
    path = Path(path)
    for folder in (path.parent, path.parent.parent):
        files = RunFiles(folder)
        if files.is_run():
            return dict(files.read_config()["env"])
    return None


def policy_from_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> Policy:
    """The trained policy alone (for actors and the evaluator), in eval mode."""
    return policy_from_payload(load_checkpoint(path, map_location=device), device, path)


def policy_from_payload(payload: dict[str, Any], device: str | torch.device = "cpu",
                        path: str | Path = "the checkpoint") -> Policy:
    """The policy of an already loaded checkpoint, in eval mode. A policy config this code cannot build
    (a key it does not know) or weights that do not fit it is one ``CheckpointError`` naming ``path``:
    the evaluator builds the policy here, in its driver, before any actor starts."""
    try:
        policy = PolicySpec.from_dict(payload).build()
    except (UserError, TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: its policy config cannot be built by this code ({exc}); evaluate it "
                              "with the version of the project that trained it") from None
    try:
        policy.load_state_dict(payload["model"])
    except RuntimeError as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        detail = " ".join(lines[:2]) + (f" and {len(lines) - 2} more" if len(lines) > 2 else "")
        raise CheckpointError(f"{path}: its weights do not fit its policy config ({detail}); the file is "
                              "not one the learner wrote, or was edited") from None
    return policy.to(device).eval()


def capture_rng_states() -> dict[str, Any]:
    numpy_state = np.random.get_state()
    states: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "bit_generator": numpy_state[0],
            "keys": numpy_state[1].tolist(),
            "position": int(numpy_state[2]),
            "has_gauss": int(numpy_state[3]),
            "cached_gaussian": float(numpy_state[4]),
        },
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def restore_rng_states(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    numpy_state = states["numpy"]
    np.random.set_state(
        (
            numpy_state["bit_generator"],
            np.asarray(numpy_state["keys"], dtype=np.uint32),
            numpy_state["position"],
            numpy_state["has_gauss"],
            numpy_state["cached_gaussian"],
        )
    )
    version, internal, gauss_next = states["python"]
    random.setstate((version, tuple(internal), gauss_next))
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])
