"""The objects that cross a component boundary, each with one type and one home.

The learner, the evaluator, the env actors and the tools that read a run all speak in these types, so a
field is added or renamed in one place. Each has ``to_dict`` / ``from_dict`` for the JSON files and
Ray calls it travels through. Nothing here imports torch or Ray at module level: the controller is pure
logic and must stay light.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from common.policy import Policy


class Trigger(enum.StrEnum):
    """Why the controller ended a stage (or ``NONE``): the metrics label and the log field."""

    NONE = "none"
    FORCED = "forced"
    STEP_BUDGET = "step_budget"
    DROP_PAST_PEAK = "drop_past_peak"
    PLATEAU = "plateau"
    LATE_RESULT = "late_result"


@dataclass(frozen=True)
class PolicySpec:
    """What rebuilds the network that a set of weights belongs to: the policy config (as plain data),
    the state size and the action bounds of the tanh head."""

    policy_config: dict[str, Any]
    state_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "state_dim", int(self.state_dim))
        object.__setattr__(self, "action_low", tuple(float(x) for x in self.action_low))
        object.__setattr__(self, "action_high", tuple(float(x) for x in self.action_high))
        if len(self.action_low) != len(self.action_high):
            raise ValueError(f"action bounds differ in length: {len(self.action_low)} and "
                             f"{len(self.action_high)}")

    @classmethod
    def of(cls, policy_config: Any, state_dim: int, action_low: Any, action_high: Any) -> PolicySpec:
        """From a PolicyConfig dataclass (or its dict) and bounds of any sequence type."""
        config = policy_config if isinstance(policy_config, dict) else dataclasses.asdict(policy_config)
        return cls(config, state_dim, tuple(action_low), tuple(action_high))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicySpec:
        return cls(dict(data["policy_config"]), data["state_dim"], data["action_low"], data["action_high"])

    def to_dict(self) -> dict[str, Any]:
        return {"policy_config": dict(self.policy_config), "state_dim": self.state_dim,
                "action_low": list(self.action_low), "action_high": list(self.action_high)}

    def build(self) -> Policy:
        """The untrained network (identity state encoding until weights are loaded)."""
        from common.config import from_dict
        from common.policy import PolicyConfig, build_policy

        return build_policy(from_dict(PolicyConfig, self.policy_config), self.state_dim, self.action_low,
                            self.action_high)


@dataclass(frozen=True)
class WeightsVersion:
    """One snapshot of the learner's weights handed to evaluation: its number (increasing over the run),
    the gradient step it was taken at and the stage it belongs to."""

    version: int
    step: int
    stage: int

    def __post_init__(self) -> None:
        if self.stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {self.stage}")


@dataclass(frozen=True)
class EpisodeResult:
    """One closed-loop episode of one weights version on one seed."""

    seed: int
    success: bool
    steps: int
    episode_return: float
    wall_seconds: float
    version: int

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class EvalResult:
    """Success count of one evaluated version: what the controller judges."""

    version: int
    step: int
    stage: int
    successes: int
    episodes: int
    mean_return: float | None = None
    """Mean episode return (the task's dense reward): breaks ties in success for the best checkpoint."""

    def __post_init__(self) -> None:
        if self.stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {self.stage}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be at least 1, got {self.episodes}")
        if not 0 <= self.successes <= self.episodes:
            raise ValueError(f"successes must lie in 0..{self.episodes}, got {self.successes}")

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes

    def describe(self) -> str:
        return f"{self.success_rate:.2f} ({self.successes}/{self.episodes}) at version {self.version}"


@dataclass(frozen=True)
class Evaluation:
    """A finished evaluation of one version on its seed list: one line of ``eval.jsonl``."""

    version: int
    step: int
    stage: int
    successes: int
    episodes: int
    success_rate: float
    ci_low: float
    ci_high: float
    wall_seconds: float
    episodes_per_second: float
    actor_deaths: int
    results: list[dict[str, Any]] = field(default_factory=list)
    """The episodes (``EpisodeResult.to_dict()``), in seed-list order."""
    reused_episodes: int = 0
    """Episodes an interrupted run had played (resumed, not replayed): ``wall_seconds`` and
    ``episodes_per_second`` cover only the others."""
    top_up_episodes: int = 0
    """Of ``episodes``, those played on the evaluator's top-up seeds to confirm a decision
    (``controller.confirm_episodes``); a record whose episodes all are is the top-up itself."""

    @property
    def is_top_up(self) -> bool:
        return self.top_up_episodes == self.episodes

    @property
    def mean_return(self) -> float | None:
        returns = [episode["episode_return"] for episode in self.results]
        return sum(returns) / len(returns) if returns else None

    def result(self) -> EvalResult:
        return EvalResult(version=self.version, step=self.step, stage=self.stage, successes=self.successes,
                          episodes=self.episodes, mean_return=self.mean_return)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Evaluation:
        return cls(**{name: data[name] for name in cls.__dataclass_fields__ if name in data})
