"""What the Markdown pages and the docstrings cite exists: every command's
module and flags, every ``module.name`` and every repository path."""

from __future__ import annotations

import ast
import contextlib
import importlib
import io
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIP = {".venv", "build", ".git", ".pytest_cache", "runs", "outputs", "cache"}

COMMANDS = {"python train.py": ("epi_orm_keras.commands.train", []),
            "epi-orm-train": ("epi_orm_keras.commands.train", []),
            "python evaluate.py": ("epi_orm_keras.commands.evaluate", []),
            "epi-orm-evaluate": ("epi_orm_keras.commands.evaluate", []),
            "epi-orm-cache build": ("epi_orm_keras.commands.cache", ["build"])}
"""The project's command names and the module each runs."""

OURS = ("epi_orm_keras", "benchmarks", "experiments", "results")
OUTPUTS = ("runs/", "outputs/", "cache/", "renders/", "gpu_bundle/")
"""Folders commands write: a path under them is an output, not a file to find."""

COMMAND = re.compile(r"(python (?:train|evaluate)\.py|epi-orm-(?:train|evaluate)|epi-orm-cache build|"
                     r"python -m (?:" + "|".join(OURS) + r")(?:\.\w+)+)([^`\n]*)")
REFERENCE = re.compile(r"`((?:" + "|".join(OURS) + r")\.[\w.]+)`")
PATH = re.compile(r"`((?:epi_orm_keras|benchmarks|experiments|results|tests|\.ci)/[\w./-]*)`")


def _texts():
    """``(file, text)`` of every Markdown page and every Python docstring."""
    for path in sorted(ROOT.rglob("*")):
        if SKIP & set(path.relative_to(ROOT).parts) or not path.is_file():
            continue
        if path.suffix == ".md":
            yield path, path.read_text()
        elif path.suffix == ".py":
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef)):
                    doc = ast.get_docstring(node)
                    if doc:
                        yield path, doc


def _joined(text: str) -> str:
    """Shell continuation lines joined."""
    return re.sub(r"\\\s*\n\s*", " ", text)


def _help(module: str, before: list) -> str:
    """The help text of every flag (``--help-all`` where a parser has it)."""
    for flag in ("--help-all", "--help"):
        out = io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()), \
                pytest.raises(SystemExit) as ended:
            importlib.import_module(module).main(before + [flag])
        if ended.value.code == 0:
            return out.getvalue()
    raise AssertionError(f"{module} {' '.join(before)}: no --help")


def _commands():
    found = {}
    for path, text in _texts():
        for match in COMMAND.finditer(_joined(text)):
            name, rest = match.group(1), match.group(2)
            module, before = COMMANDS.get(name, (name.removeprefix("python -m "), []))
            words = rest.split()
            if not before and words and re.fullmatch(r"[a-z]+", words[0]):
                before = [words[0]]                      # a subcommand (gpu_train pack)
            flags = {w.split("=")[0] for w in words if re.fullmatch(r"--[a-z][a-z0-9-]*(=.*)?", w)}
            found.setdefault((module, tuple(before)), {}).setdefault(
                path.relative_to(ROOT).as_posix(), set()).update(flags)
    return found


def test_every_cited_command_and_flag_exists():
    found = _commands()
    assert ("epi_orm_keras.commands.train", ()) in found            # the scan finds commands
    missing = []
    for (module, before), places in sorted(found.items()):
        try:
            text = _help(module, list(before))
        except ModuleNotFoundError:
            missing.append(f"{module}: no such module (cited in {sorted(places)})")
            continue
        known = set(re.findall(r"--[a-z][a-z0-9-]*", text))
        for place, flags in sorted(places.items()):
            missing += [f"{place}: {module} {' '.join(before)} {flag}"
                        for flag in sorted(flags - known)]
    assert missing == []


def _resolves(dotted: str) -> bool:
    parts = dotted.rstrip(".").split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        for name in parts[cut:]:
            if not hasattr(obj, name):
                return False
            obj = getattr(obj, name)
        return True
    return False


def test_every_cited_module_name_resolves():
    cited = {(m, path.relative_to(ROOT).as_posix())
             for path, text in _texts() for m in REFERENCE.findall(text)}
    assert cited
    assert sorted(f"{place}: {name}" for name, place in cited if not _resolves(name)) == []


def test_every_cited_repository_path_exists():
    cited = {(p, path.relative_to(ROOT).as_posix())
             for path, text in _texts() for p in PATH.findall(text)}
    assert cited
    missing = sorted(f"{place}: {p}" for p, place in cited
                     if not any(ch in p for ch in "<*{") and not p.startswith(OUTPUTS)
                     and not (ROOT / p.rstrip("/")).exists())
    assert missing == []
