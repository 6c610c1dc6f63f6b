"""docs/config.md is generated from the config dataclasses: every key documented, the page current."""

from __future__ import annotations

from dataclasses import dataclass, field

from learner.config import RunConfig
from learner.config_reference import (
    REFERENCE,
    collect_keys,
    describe_keys,
    main,
    reference,
    tables,
    undocumented,
)


@dataclass
class Inner:
    """An inner table."""

    depth: int = 2
    """How deep."""


@dataclass
class Toy:
    """A toy config."""

    # a comment is not a description
    width: int = 3
    mode: str = "a"
    """Which mode."""
    inner: Inner = field(default_factory=Inner)


def test_every_key_of_the_run_config_has_a_description_and_the_page_is_current():
    keys = collect_keys()
    assert undocumented(keys) == []
    assert len(keys) == len({key.name for key in keys}) > 90
    assert REFERENCE.read_text() == reference(), "stale: run python -m learner.config_reference"
    assert main(["--check"]) == 0


def test_a_key_without_a_docstring_below_it_is_undocumented_and_sub_tables_are_walked():
    keys = collect_keys(Toy)
    assert [key.name for key in keys] == ["width", "mode", "inner.depth"]
    assert undocumented(keys) == ["width"]
    assert [(key.doc, key.default) for key in keys[1:]] == [("Which mode.", "a"), ("How deep.", 2)]
    assert [name for name, _ in tables(Toy)] == ["inner"]


def test_the_page_shows_the_quickstart_defaults_and_help_the_first_sentence(tmp_path, capsys):
    text = reference()
    assert "- **`env.n_points`** (int, default `256`): Points per observation cloud" in text
    assert '("ee" \\| "base" \\| "world", default `"ee"`)' in text
    assert "## [policy.gp2e]" in text and "- **`controller.confirm_episodes`**" in text
    assert RunConfig().env.n_points == 256
    window = "Trend rule: the last evaluations of the stage whose pooled slope is judged."
    assert f"  controller.window = 5: {window}" in describe_keys().splitlines()
    stale = tmp_path / "config.md"
    stale.write_text("old")
    assert main(["--check", "--out", str(stale)]) == 1
    assert "is stale" in capsys.readouterr().err
