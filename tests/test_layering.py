"""The import rules that keep the components apart (docs/design.md): ``evaluator`` never imports
``learner``; ``actors`` imports neither ``learner`` nor ``evaluator``; ``common`` imports none of the three.
Imports inside functions count too: a lazy import crosses a boundary as much as a top-level one."""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "common": {"actors", "learner", "evaluator"},
    "actors": {"learner", "evaluator"},
    "evaluator": {"learner"},
}


def imported_packages(path: Path) -> set[tuple[str, int]]:
    """(top-level package, line) of every import statement in the file."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found |= {(alias.name.split(".")[0], node.lineno) for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add((node.module.split(".")[0], node.lineno))
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_nothing_above_it(package: str) -> None:
    crossings = [f"{path.relative_to(REPO)}:{line} imports {imported}"
                 for path in sorted((REPO / package).rglob("*.py"))
                 for imported, line in sorted(imported_packages(path)) if imported in FORBIDDEN[package]]
    assert not crossings, "\n".join(crossings)


def test_the_rule_sees_lazy_imports(tmp_path: Path) -> None:
    module = tmp_path / "module.py"
    module.write_text("def f():\n    from learner.trainer import Trainer\n    import evaluator.stats\n")
    assert imported_packages(module) == {("learner", 2), ("evaluator", 3)}


def test_every_error_a_user_can_fix_is_a_user_error_and_one_line_with_exit_code_2(capsys):
    """run_cli turns exactly the UserError family (and a missing file) into one line and exit 2."""
    from actors.pool import WorkerStartError
    from common.cli import USAGE_EXIT_CODE, run_cli
    from common.config import ConfigError
    from common.data.demos import DemoError
    from common.data.shards import ShardError
    from common.envs.cpu_path import CpuPathError
    from common.envs.errors import EnvError
    from common.errors import UserError
    from common.jsonl import JsonlError
    from common.run_files import RunDirError

    for error in (ConfigError, EnvError, CpuPathError, WorkerStartError, DemoError, ShardError, JsonlError,
                  RunDirError, FileNotFoundError):
        def failing(_argv, error=error):
            raise error("what to fix, and how")

        assert error is FileNotFoundError or issubclass(error, UserError)
        assert run_cli(failing, []) == USAGE_EXIT_CODE
        assert capsys.readouterr().err == "error: what to fix, and how\n"

    def crashing(_argv):
        raise RuntimeError("a bug")

    with pytest.raises(RuntimeError):
        run_cli(crashing, [])
