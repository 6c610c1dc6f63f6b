"""A whole Fill-v0 expert episode generated and converted on the real soft-body simulator (CPU path).

The suite's longest test: 1,290 s in a full run on 2 cores, where it shares them with the in-order
tests; one of the ``ALONGSIDE_UNITS`` (conftest.py) that run beside those.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import pytest
from test_convert import check_against_source, generate_demos

from actors.convert import convert
from common.envs import EnvConfig


@pytest.mark.slow
def test_fill_expert_demo_converts_from_its_initial_state(ray_cluster, tmp_path: Path) -> None:
    """A full Fill-v0 expert episode (about 90 steps): recorded with env_init_state only, replayed from it."""
    from mani_skill2.utils.io_utils import load_json

    demos = generate_demos(tmp_path / "demos", "Fill-v0", 1, 1)
    document = load_json(demos.with_suffix(".json"))
    assert document["env_info"]["env_id"] == "Fill-v0" and document["env_info"]["max_episode_steps"] == 250
    [record] = document["episodes"]
    assert record["info"]["success"]
    with h5py.File(demos, "r") as h5:
        group = h5["traj_0"]
        assert set(group) >= {"actions", "success", "env_init_state"} and "env_states" not in group
        assert group["actions"].shape == (record["elapsed_steps"], 7)
    summary = convert(demos, tmp_path / "shards", EnvConfig(task="Fill-v0", sim_device="cpu"), workers=2,
                      progress=False)
    assert (summary.n_converted, summary.n_excluded, summary.n_clipped_steps) == (1, 0, 0)
    check_against_source(demos, tmp_path / "shards", arm_joints=7)
