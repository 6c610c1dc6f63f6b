"""connect_ray on a machine without a cluster: the local Ray's workers keep the driver's priority."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

PROBE = textwrap.dedent("""
    import os
    import ray
    from actors.ray_work import connect_ray

    connect_ray(None, num_cpus=1)

    @ray.remote
    def niceness():
        return os.nice(0)

    print("niceness", ray.get(niceness.remote()))
    ray.shutdown()
""")


def worker_niceness(environment: dict[str, str]) -> int:
    result = subprocess.run([sys.executable, "-c", PROBE], env=environment, capture_output=True, text=True,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    lines = [line for line in result.stdout.splitlines() if line.startswith("niceness")]
    assert result.returncode == 0 and lines, result.stderr[-2000:]
    return int(lines[-1].split()[1])


@pytest.mark.parametrize("user_setting", [None, "7"])
def test_local_ray_workers_run_at_the_drivers_priority_unless_the_user_says(user_setting):
    environment = {key: value for key, value in os.environ.items()
                   if key not in ("RAY_ADDRESS", "RAY_worker_niceness")}
    if user_setting is not None:
        environment["RAY_worker_niceness"] = user_setting
    expected = os.nice(0) + (0 if user_setting is None else int(user_setting))
    assert worker_niceness(environment) == min(expected, 19)
