"""The import rules that keep the components apart (docs/design.md): ``evaluator`` never imports
``learner``; ``actors`` imports neither ``learner`` nor ``evaluator``; ``common`` imports none of the three;
and no two modules of the project import each other, directly or round a longer circle. Imports inside
functions count too: a lazy import crosses a boundary, or closes a circle, as much as a top-level one."""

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


PACKAGES = ("common", "actors", "learner", "evaluator")


def project_modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            name = ".".join(path.relative_to(REPO).with_suffix("").parts)
            modules[name.removesuffix(".__init__")] = path
    return modules


def imported_modules(path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules a file imports: ``from package import module`` names the module, not the
    package (whose ``__init__`` every submodule import runs anyway)."""
    def owner(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found |= {owner(alias.name) for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            submodules = {f"{node.module}.{alias.name}" for alias in node.names} & modules.keys()
            found |= submodules or {owner(node.module)}
    return found - {None}


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles = []

    def visit(module: str) -> None:
        index[module] = low[module] = len(index)
        stack.append(module)
        for other in sorted(graph[module]):
            if other not in index:
                visit(other)
                low[module] = min(low[module], low[other])
            elif other in stack:
                low[module] = min(low[module], index[other])
        if low[module] == index[module]:
            group = []
            while not group or group[-1] != module:
                group.append(stack.pop())
            if len(group) > 1:
                circles.append(sorted(group))

    for module in sorted(graph):
        if module not in index:
            visit(module)
    return circles


def test_no_module_of_the_project_is_in_an_import_circle() -> None:
    modules = project_modules()
    graph = {name: imported_modules(path, modules) - {name} for name, path in modules.items()}
    assert import_circles(graph) == []
    assert import_circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_rule_sees_lazy_imports(tmp_path: Path) -> None:
    module = tmp_path / "module.py"
    module.write_text("def f():\n    from learner.trainer import Trainer\n    import evaluator.stats\n")
    assert imported_packages(module) == {("learner", 2), ("evaluator", 3)}


def test_every_error_a_user_can_fix_is_a_user_error_and_one_line_with_exit_code_2(capsys):
    """run_cli turns exactly the UserError family (and a missing file) into one line and exit 2."""
    from actors.pool import WorkerStartError
    from common.atomic import WriteError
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
                  RunDirError, WriteError, FileNotFoundError):
        def failing(_argv, error=error):
            raise error("what to fix, and how")

        assert error is FileNotFoundError or issubclass(error, UserError)
        assert run_cli(failing, []) == USAGE_EXIT_CODE
        assert capsys.readouterr().err == "error: what to fix, and how\n"

    def crashing(_argv):
        raise RuntimeError("a bug")

    with pytest.raises(RuntimeError):
        run_cli(crashing, [])
