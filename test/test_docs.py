"""README.md and docs/ stay in step with the code.

- docs/cli.md's block names every ``objcd`` subcommand; every ``objcd SUB --option`` written
  anywhere in README.md or docs/ exists in the parser (and its documented choices are the
  parser's); the same for ``scripts/demo`` options against the module scripts/demo runs;
- the parameter table equals the one generated from ``objcd_ros.pipeline.params``; every
  ``-p NAME:=`` written in the docs is a real parameter;
- status codes, skip reasons, links, module names (``objcd_ros.x.y``) and repository paths
  written in the docs are the code's / exist (so a moved module shows up here).
Each failure says what to add or change, and where.
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path
from typing import Dict, Iterator, List, Tuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
CLI_PAGE = ROOT / "docs" / "cli.md"
PARAM_PAGE = ROOT / "docs" / "node.md"
README_MAX_LINES = 175
FENCE = re.compile(r"^```.*?$(.*?)^```", re.S | re.M)
OPTION = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")
CHOICES = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)[ =]([\w.-]+(?:\|[\w.-]+)+)")
COMMAND = re.compile(r"^(?:\$\s+)?(?:PYTHONPATH=\S+\s+)?(?:ros2 run objcd_ros |\.venv/bin/)?(objcd|scripts/demo)\b(.*)$")


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def _commands(text: str) -> Iterator[Tuple[str, str]]:
    """(program, rest of the command line) of every objcd / scripts/demo command written in
    fenced blocks (with indented or backslash continuation lines) and in inline code."""
    for block in FENCE.findall(text):
        current = None
        for line in block.splitlines():
            stripped = line.split(" # ")[0].split("  #")[0].rstrip()
            m = COMMAND.match(stripped.strip())
            if m and not line[:1].isspace():
                if current:
                    yield current
                current = (m.group(1), m.group(2))
            elif current and (line[:1].isspace() or current[1].endswith("\\")) and stripped.strip():
                current = (current[0], current[1].rstrip("\\") + " " + stripped.strip())
            else:
                if current:
                    yield current
                current = None
        if current:
            yield current
    prose = FENCE.sub("", text)
    for span in re.findall(r"`([^`\n]+)`", prose):
        m = COMMAND.match(span.strip())
        if m:
            yield m.group(1), m.group(2)


def _subparsers() -> Dict[str, argparse.ArgumentParser]:
    from objcd_ros.cli import build_parser

    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _nested(parser: argparse.ArgumentParser) -> Dict[str, argparse.ArgumentParser]:
    """A subcommand's own subcommands (``objcd import socd``), else {}."""
    return next((dict(a.choices) for a in parser._actions if isinstance(a, argparse._SubParsersAction)), {})


def _options(parser: argparse.ArgumentParser) -> Dict[str, argparse.Action]:
    return {s: a for a in parser._actions for s in a.option_strings}


def _check_line(where: str, prog: str, rest: str, options: Dict[str, argparse.Action]) -> List[str]:
    problems = []
    for opt in OPTION.findall(rest):
        if opt not in options:
            problems.append(f"{where}: `{prog}` has no option {opt} (documented in: {prog}{rest[:80]})")
    for opt, listed in CHOICES.findall(rest):
        action = options.get(opt)
        if action is not None and action.choices is not None:
            real = {str(c) for c in action.choices}
            if set(listed.split("|")) != real:
                problems.append(f"{where}: `{prog} {opt}` is documented as {listed}, the parser accepts "
                                f"{'|'.join(sorted(real))}")
    return problems


def test_cli_page_documents_every_subcommand():
    subs = _subparsers()
    blocks = "\n".join(FENCE.findall(CLI_PAGE.read_text()))
    documented = {m.group(1) for m in re.finditer(r"^objcd ([a-z][a-z0-9-]*(?: [a-z][a-z0-9-]*)?)", blocks, re.M)}
    names = {f"{s} {n}" if n else s for s, p in subs.items() for n in (sorted(_nested(p)) or [""])}
    missing = sorted(n for n in names if not any(d == n or (" " not in n and d.split()[0] == n) for d in documented))
    assert not missing, ("docs/cli.md's command block lacks " + ", ".join(f"`objcd {s}`" for s in missing)
                         + ": add a line for each (its usage: `objcd NAME --help`)")


def test_every_documented_objcd_command_and_option_exists():
    subs = _subparsers()
    problems, seen = [], 0
    for page in PAGES:
        for prog, rest in _commands(page.read_text()):
            if prog != "objcd":
                continue
            words = rest.split()
            if not words or words[0].startswith("-") or not re.fullmatch(r"[a-z][a-z0-9-]*", words[0]):
                continue  # `objcd --help`, `objcd SUBCOMMAND ...`
            seen += 1
            sub = words[0]
            if sub not in subs:
                problems.append(f"{_rel(page)}: `objcd {sub}` is not a subcommand (real: {', '.join(sorted(subs))})")
                continue
            parser, prog, tail = subs[sub], f"objcd {sub}", rest[rest.index(sub) + len(sub):]
            nested = _nested(parser)
            if nested and tail.split() and tail.split()[0] in nested:  # e.g. objcd import socd ...
                inner = tail.split()[0]
                parser, prog, tail = nested[inner], f"{prog} {inner}", tail[tail.index(inner) + len(inner):]
            problems += _check_line(_rel(page), prog, tail, _options(parser))
    assert seen > 20, seen  # the parser of this test found the documented commands
    assert not problems, "\n".join(problems)


def _demo_options() -> Dict[str, argparse.Action]:
    """Options of the module scripts/demo runs, read from its --help (choices too)."""
    module = re.search(r"-m\s+([\w.]+)", (ROOT / "scripts" / "demo").read_text()).group(1)
    out = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    found: Dict[str, argparse.Action] = {}
    for opt, choices in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)(?: \{([^}]*)\})?", out.stdout):
        if opt not in found or choices:
            found[opt] = argparse.Action([opt], opt, choices=choices.split(",") if choices else None)
    return found


def test_documented_demo_options_exist():
    options = _demo_options()
    assert "--detections" in options and options["--detections"].choices
    problems, seen = [], 0
    for page in PAGES:
        for prog, rest in _commands(page.read_text()):
            if prog == "scripts/demo":
                seen += 1
                problems += _check_line(_rel(page), prog, rest, options)
    assert seen >= 2, "README.md and docs/replay.md show scripts/demo"
    assert not problems, "\n".join(problems)


def test_readme_keeps_the_two_commands_and_stays_short():
    text = (ROOT / "README.md").read_text()
    lines = [line.split("#")[0].strip() for block in FENCE.findall(text) for line in block.splitlines()]
    assert "scripts/demo" in lines and "scripts/test" in lines, "README.md must show `scripts/demo` and `scripts/test`"
    n = len(text.splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines (at most {README_MAX_LINES}): move detail into docs/"


def test_parameter_table_matches_the_declared_parameters():
    from objcd_ros.pipeline.params_doc import HEADER, markdown_table

    want = markdown_table().splitlines()
    pages = [p for p in PAGES if HEADER[0] in p.read_text()]
    assert PARAM_PAGE in pages, f"{_rel(PARAM_PAGE)} lost its parameter table"
    for page in pages:
        lines = page.read_text().splitlines()
        start = lines.index(HEADER[0])
        have = []
        for line in lines[start:]:
            if not line.startswith("|"):
                break
            have.append(line)
        extra = [r for r in have if r not in want]
        missing = [r for r in want if r not in have]
        assert have == want, (f"{_rel(page)}'s parameter table differs from objcd_ros/pipeline/params.py; "
                              "replace it with the output of `python -m objcd_ros.pipeline.params_doc`.\n"
                              "rows to add or correct:\n" + "\n".join(missing)
                              + "\nrows to remove:\n" + "\n".join(extra))


def test_parameters_set_in_the_docs_exist():
    from objcd_ros.pipeline.params import PARAMS

    problems = []
    for page in PAGES:
        for name in re.findall(r"(?:-p\s+|--node-arg=)([a-z_]+):=", page.read_text()):
            if name not in PARAMS:
                problems.append(f"{_rel(page)}: `-p {name}:=...` is not a change_node parameter")
    assert not problems, "\n".join(problems)


def test_status_codes_and_skip_reasons_in_the_docs_are_the_codes():
    from objcd_ros.model.status import ChangeStatus
    from objcd_ros.pipeline.skip import SkipReason

    problems = []
    names = "|".join(s.name for s in ChangeStatus)
    for page in PAGES:
        for name, value in re.findall(rf"\b({names})(?: |=| = )(\d)\b", page.read_text()):
            if ChangeStatus[name].value != int(value):
                problems.append(f"{_rel(page)}: {name} {value}, but ChangeStatus.{name} = {ChangeStatus[name].value}")
    node = PARAM_PAGE.read_text()
    problems += [f"{_rel(PARAM_PAGE)} does not name the skip reason `{r.value}`" for r in SkipReason
                 if f"`{r.value}`" not in node]
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_links_and_named_pages_exist(page):
    text = page.read_text()
    targets = [t for t in re.findall(r"\]\(([^)#\s]+)", text) if not re.match(r"[a-z]+:", t)]
    missing = [t for t in targets if not (page.parent / t).exists()]
    missing += [t for t in re.findall(r"\bdocs/[\w-]+\.md", text) if not (ROOT / t).exists()]
    assert not missing, f"{_rel(page)} links to missing files: {missing}"


def _resolve(name: str) -> str:
    """'' when ``objcd_ros.a.b.c`` is a module of this tree or an attribute of one, else why not.
    Modules are found as files; attributes by importing (a module whose third-party
    imports are missing here, e.g. rclpy, is taken as it is)."""
    import importlib

    parts = name.split(".")
    k = max((k for k in range(1, len(parts) + 1)
             if ROOT.joinpath(*parts[:k]).with_suffix(".py").is_file()
             or (ROOT.joinpath(*parts[:k]) / "__init__.py").is_file()), default=0)
    if k == 0:
        return "no such module"
    if k == len(parts):
        return ""
    try:
        obj = importlib.import_module(".".join(parts[:k]))
    except ImportError as exc:
        if (getattr(exc, "name", "") or "").startswith("objcd_ros"):
            raise
        return ""
    for attr in parts[k:]:
        if not hasattr(obj, attr):
            return f"{'.'.join(parts[:k])} has no {attr}"
        obj = getattr(obj, attr)
    return ""


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_module_names_and_paths_in_the_docs_exist(page):
    text = page.read_text()
    problems = [f"{name}: {why}" for name in sorted(set(re.findall(r"\bobjcd_ros(?:\.[A-Za-z_]\w*)+", text)))
                for why in [_resolve(name)] if why]
    for path in sorted(set(re.findall(r"(?<![\w./-])((?:objcd_ros|bench|config|test|scripts|launch|interfaces)"
                                      r"/[\w./*{},<>-]*[\w/*}>])", text))):
        placeholder = any(c in path for c in "*{<") or re.search(r"/[A-Z_]+(?:\.|/|$)", path)
        looks_like_a_path = path.startswith("scripts/") or path.endswith("/") or re.search(r"\.\w+$", path)
        if looks_like_a_path and not placeholder and not (ROOT / path).exists():
            problems.append(f"{path}: no such file or folder")
    assert not problems, f"{_rel(page)} names what does not exist (moved?):\n" + "\n".join(problems)
