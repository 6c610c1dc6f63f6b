"""``python -m learner.config_reference``: docs/config.md, every run config key with what it does.

The reference is generated from the config dataclasses themselves: each table is a dataclass, each key
a field, and each field's documentation is the string literal written right below it (an attribute
docstring, read from the source, since Python keeps none at run time). The defaults shown are the
quickstart's, what ``python -m learner.main`` runs with no arguments. ``--check`` exits 1 when the
page is stale or a key has no documentation (the tests run it), so a new key cannot go undocumented.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import sys
import textwrap
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.atomic import write_atomically
from common.cli import run_cli
from learner.config import RunConfig

REFERENCE = Path(__file__).resolve().parents[1] / "docs" / "config.md"
HEADER = """# Config reference

Every key of a run config, generated from the config dataclasses by `python -m learner.config_reference`
(a test fails when this page is stale or a key has no description). Set a key in a TOML table of a
`--config` file (`[trainer]` then `batch_size = 64`) or on the command line (`--set trainer.batch_size=64`);
later files win over earlier ones and `--set` wins over all. The defaults are the quickstart's: what
`python -m learner.main` runs with no arguments (`configs/quickstart.toml` writes them out).
"""


@dataclass(frozen=True)
class Key:
    """One config key: its dotted name, its annotation as written, its default and its description."""

    name: str
    type: str
    default: Any
    doc: str


def field_docs(cls: type) -> dict[str, tuple[str, str]]:
    """Per field of dataclass ``cls``: (annotation as written, the docstring below it or "")."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for index, statement in enumerate(body):
        if not isinstance(statement, ast.AnnAssign) or not isinstance(statement.target, ast.Name):
            continue
        following = body[index + 1] if index + 1 < len(body) else None
        doc = ""
        if (isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)):
            doc = inspect.cleandoc(following.value.value)
        docs[statement.target.id] = (ast.unparse(statement.annotation), doc)
    return docs


def table_doc(cls: type) -> str:
    """The class docstring, its reST literals as Markdown code."""
    return inspect.cleandoc(cls.__doc__ or "").replace("``", "`")


def type_name(hint: Any, written: str) -> str:
    """A choice of literals as its values ("a" | "b"), anything else as written."""
    if typing.get_origin(hint) is typing.Literal:
        return " \\| ".join(toml_value(value) for value in typing.get_args(hint))
    return written.replace("|", "\\|")


def collect_keys(cls: type = RunConfig, defaults: Any = None, prefix: str = "") -> list[Key]:
    """Every leaf key under ``cls`` in declaration order; a field holding a dataclass is a sub-table."""
    defaults = defaults if defaults is not None else cls()
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    keys = []
    for item in dataclasses.fields(cls):
        name = f"{prefix}{item.name}"
        value = getattr(defaults, item.name)
        if dataclasses.is_dataclass(hints[item.name]):
            keys.extend(collect_keys(hints[item.name], value, f"{name}."))
        else:
            annotation, doc = docs[item.name]
            keys.append(Key(name, type_name(hints[item.name], annotation), value, doc))
    return keys


def tables(cls: type = RunConfig, prefix: str = "") -> list[tuple[str, type]]:
    """(dotted table name, dataclass) of every table, sub-tables after their parent."""
    found = []
    hints = typing.get_type_hints(cls)
    for item in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[item.name]):
            found.append((f"{prefix}{item.name}", hints[item.name]))
            found.extend(tables(hints[item.name], f"{prefix}{item.name}."))
    return found


def toml_value(value: Any) -> str:
    """A default as it would be written in TOML (None: the key is left out)."""
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, dict):
        return "{}" if not value else repr(value)
    return repr(value)


def undocumented(keys: list[Key]) -> list[str]:
    return [key.name for key in keys if not key.doc]


def first_sentence(doc: str) -> str:
    """The description's first sentence, for ``--help``."""
    text = " ".join(doc.split())
    end = text.find(". ")
    return text if end < 0 else text[:end + 1]


def describe_keys() -> str:
    """Every key with its default and the first sentence of its description, for ``--help``."""
    return "\n".join(f"  {key.name} = {toml_value(key.default)}: {first_sentence(key.doc)}"
                     for key in collect_keys())


def reference() -> str:
    """The page: per table its purpose, then each key with type, default and description."""
    keys = collect_keys()
    lines = [HEADER]
    for table, cls in tables():
        lines += [f"## [{table}]", "", " ".join(table_doc(cls).split()), ""]
        for key in keys:
            if key.name.rsplit(".", 1)[0] == table:
                doc = " ".join(key.doc.split())
                lines.append(f"- **`{key.name}`** ({key.type}, default `{toml_value(key.default)}`): {doc}")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m learner.config_reference",
                                     description=__doc__.split("\n\n")[0].split(": ", 1)[1])
    parser.add_argument("--check", action="store_true",
                        help="write nothing; exit 1 if docs/config.md is stale or a key is undocumented")
    parser.add_argument("--out", type=Path, default=REFERENCE,
                        help="where the page goes (default docs/config.md)")
    args = parser.parse_args(argv)
    keys = collect_keys()
    missing = undocumented(keys)
    if missing:
        print(f"keys without a description (write a docstring below the field): {', '.join(missing)}",
              file=sys.stderr)
        return 1
    text = reference()
    if args.check:
        if not args.out.is_file() or args.out.read_text() != text:
            print(f"{args.out} is stale; run python -m learner.config_reference", file=sys.stderr)
            return 1
        return 0
    write_atomically(args.out, text)
    print(f"wrote {args.out} ({len(keys)} keys)")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
