"""A run directory's files, named in one place, and the run state that ``--resume`` continues from.

``learner.main`` writes a run directory; the report, the table, the video tool, the benchmarks and the
tests read it. They all find its files through ``RunFiles`` so a name changes in one place. Logs are
JSON lines (``common.jsonl``), whole files are written atomically (``common.atomic``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.atomic import write_atomically
from common.errors import UserError


class RunDirError(UserError):
    """A run directory that cannot be read as one (missing or damaged files); names the file."""


@dataclass(frozen=True)
class RunFiles:
    """The paths of one run directory."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def config(self) -> Path:
        """The full run config (``RunConfig`` as JSON), written before training starts."""
        return self.root / "config.json"

    @property
    def state(self) -> Path:
        """``RunState``: versions handed out, counters and time, rewritten after every round."""
        return self.root / "state.json"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    @property
    def train_log(self) -> Path:
        """One line per training round (``RoundStats``)."""
        return self.root / "train.jsonl"

    @property
    def eval_log(self) -> Path:
        """One line per finished evaluation (``Evaluation``)."""
        return self.root / "eval.jsonl"

    @property
    def eval_episodes_log(self) -> Path:
        """One line per finished evaluation episode (version, seed, result), so a resumed run replays
        only the episodes of an unfinished evaluation that were lost."""
        return self.root / "eval_episodes.jsonl"

    @property
    def controller_log(self) -> Path:
        """One line per controller decision, with the controller's state after it."""
        return self.root / "controller.jsonl"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def latest(self) -> Path:
        """The checkpoint that ``--resume`` continues from."""
        return self.checkpoints / "latest.pt"

    @property
    def best(self) -> Path:
        """The run's artifact: the checkpoint the controller chose over both stages."""
        return self.root / "best.pt"

    @property
    def best_evaluation(self) -> Path:
        """``evaluator.main --json`` output for ``best.pt`` (written by the results scripts)."""
        return self.root / "eval_best.json"

    @property
    def report_png(self) -> Path:
        return self.root / "report.png"

    @property
    def report_md(self) -> Path:
        return self.root / "report.md"

    def version(self, version: int) -> Path:
        """The checkpoint of one weights version handed to the evaluator."""
        return self.checkpoints / f"v{version:04d}.pt"

    def is_run(self) -> bool:
        return self.config.is_file()

    def read_config(self) -> dict[str, Any]:
        if not self.is_run():
            raise RunDirError(f"{self.root} is not a run directory (no {self.config.name}); pass the "
                              "directory that python -m learner.main printed")
        return read_json(self.config)

    def read_summary(self) -> dict[str, Any] | None:
        return read_json(self.summary) if self.summary.is_file() else None


def read_json(path: Path) -> Any:
    """A whole-file JSON record of a run; a damaged one is a one-line error that names it."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise RunDirError(f"{path} is damaged ({exc}); restore it or start a new run") from None


@dataclass
class RunState:
    """What a run has done so far, beyond the checkpoint: ``state.json``.

    ``timing`` carries the time counters across ``--resume`` so a resumed run's summary counts its
    earlier sessions.
    """

    version: int = 0
    """The last weights version handed out (versions count from 1)."""
    submitted: list[int] = field(default_factory=list)
    """Every version handed to the evaluator, in order."""
    skipped_evals: int = 0
    """Evaluation points skipped because the evaluator was backed up."""
    rounds: int = 0
    sessions: int = 0
    """Processes that have worked on this run (1 + the number of resumes)."""
    last_submitted_step: int | None = None
    stage_two_start: int | None = None
    """The step where stage-two training began (its budget counts from here)."""
    timing: dict[str, float] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path) -> RunState:
        """The saved state, or a fresh one where none was saved yet."""
        if not path.is_file():
            return cls()
        data = read_json(path)
        known = {name: data[name] for name in cls.__dataclass_fields__ if name in data}
        try:
            return cls(**known)
        except TypeError as exc:
            raise RunDirError(f"{path} is damaged ({exc}); restore it or start a new run") from None

    def save(self, path: Path) -> None:
        write_atomically(path, json.dumps(dataclasses.asdict(self), indent=1))
