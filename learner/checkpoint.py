"""Checkpoint files: written atomically, read with ``torch.load(weights_only=True)``.

A checkpoint is a dict of tensors and plain Python values only (no numpy arrays, no dataclasses), so
the restricted unpickler can read it and a checkpoint can never run code on load. Keys:

    format, model, optimizer, step, stage, batch_size, updates_per_round, seed,
    trainer_config, policy_config, state_dim, action_low, action_high, rng, metadata

``metadata`` holds plain values the driver adds, such as the env config the policy was trained for.

``rng`` holds the torch (and CUDA), numpy and python generator states.
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.config import from_dict
from common.policy import Policy, PolicyConfig, build_policy

CHECKPOINT_FORMAT = 1


def save_checkpoint(payload: dict[str, Any], path: str | Path) -> Path:
    """Write ``payload`` to ``path`` through a temporary file and ``os.replace``: a reader (or a crash)
    sees either the previous file or the complete new one, never a torn write."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(temporary, "wb") as handle:
            torch.save(payload, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    payload = torch.load(Path(path), map_location=map_location, weights_only=True)
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: checkpoint format {payload.get('format')!r}, expected {CHECKPOINT_FORMAT}")
    return payload


def policy_from_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> Policy:
    """The trained policy alone (for actors and the evaluator), in eval mode."""
    return policy_from_payload(load_checkpoint(path, map_location=device), device)


def policy_from_payload(payload: dict[str, Any], device: str | torch.device = "cpu") -> Policy:
    """The policy of an already loaded checkpoint, in eval mode."""
    config = from_dict(PolicyConfig, payload["policy_config"])
    policy = build_policy(config, payload["state_dim"], payload["action_low"], payload["action_high"])
    policy.load_state_dict(payload["model"])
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
