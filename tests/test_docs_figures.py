"""The doc-and-test pair kept honest: every bound the tests declare with
``evidence.bound(key, value, measured=...)`` is checked against the table of
measured figures in docs/ (docs/testing.md explains the rule).

This file reads the test sources and the docs; it runs nothing else.  It
fails when

* a bound's key has no row in a docs table (a cited figure is missing), or a
  docs row is cited by no test (a stale figure);
* the measured figure, the bound or the kind differ between test and docs;
* a bound is looser than its rule allows (3x the measured figure for an
  error, see ``evidence.violation``);
* a numerical tolerance is written as a bare float literal instead of
  through ``bound``: an operand of an ordering comparison in an ``assert``, or
  a ``rel``/``abs``/``rtol``/``atol``/``tol`` keyword of any call (a line can
  opt out with a comment ``# not a tolerance: <why>``).

``test_checker_catches_*`` run the checker on small made-up trees, so that
the checker itself is shown to fail when it should.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

import pytest
from evidence import KINDS, violation

ROOT = Path(__file__).resolve().parents[1]
HEADER = re.compile(r"^\|\s*key\s*\|\s*measured\s*\|\s*bound\s*\|\s*kind\s*\|\s*test\s*\|")
OPT_OUT = "# not a tolerance:"
TOLERANCE_KEYWORDS = {"rel", "abs", "rtol", "atol", "tol"}


@dataclass(frozen=True)
class Bound:
    key: str
    value: float
    measured: float
    kind: str
    file: str
    line: int


@dataclass(frozen=True)
class Figure:
    key: str
    measured: float
    bound: float
    kind: str
    test: str
    doc: str
    line: int


def _literal(node, what, where):
    try:
        return ast.literal_eval(node)
    except ValueError:
        raise AssertionError(f"{where}: the {what} of bound() must be a literal, not {ast.unparse(node)!r}") from None


def collect_bounds(tests_dir: Path) -> tuple[list[Bound], list[str]]:
    """Every ``bound(...)`` call in ``tests_dir/*.py``, and the bare float
    tolerances found in assertions."""
    bounds, bare = [], []
    for path in sorted(tests_dir.glob("*.py")):
        if path.name in ("evidence.py", Path(__file__).name):
            continue
        text = path.read_text()
        lines = text.splitlines()
        tree = ast.parse(text, filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and _is_bound(node.func):
                where = f"{path.name}:{node.lineno}"
                if len(node.args) != 2:
                    raise AssertionError(f"{where}: bound(key, value, measured=..., kind=...) takes two positional arguments")
                kw = {k.arg: k.value for k in node.keywords}
                if "measured" not in kw:
                    raise AssertionError(f"{where}: bound() without measured=")
                kind = _literal(kw["kind"], "kind", where) if "kind" in kw else "error"
                bounds.append(Bound(_literal(node.args[0], "key", where), float(_literal(node.args[1], "value", where)),
                                    float(_literal(kw["measured"], "measured figure", where)), kind, path.name,
                                    node.lineno))
            if isinstance(node, ast.Assert):
                found = [n for n in _bare_comparisons(node.test)]
            elif isinstance(node, ast.Call):
                found = [k.value for k in node.keywords if k.arg in TOLERANCE_KEYWORDS and _is_float(k.value)]
            else:
                continue
            for lit in found:
                if OPT_OUT not in lines[lit.lineno - 1]:
                    bare.append(f"{path.name}:{lit.lineno}: {lines[lit.lineno - 1].strip()}")
    return bounds, sorted(set(bare), key=lambda s: (s.split(":")[0], int(s.split(":")[1])))


def _is_bound(func) -> bool:
    return (isinstance(func, ast.Name) and func.id == "bound") or (
        isinstance(func, ast.Attribute) and func.attr == "bound" and isinstance(func.value, ast.Name)
        and func.value.id == "evidence")


def _is_float(node) -> bool:
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        node = node.operand
    return isinstance(node, ast.Constant) and type(node.value) is float and node.value != 0.0


def _bare_comparisons(test):
    """Float literals that an assertion uses as a tolerance: operands of an
    ordering comparison (tolerance keywords are found on every call)."""
    for node in ast.walk(test):
        if isinstance(node, ast.Compare) and any(isinstance(op, (ast.Lt, ast.LtE, ast.Gt, ast.GtE)) for op in node.ops):
            for operand in [node.left, *node.comparators]:
                if _is_float(operand):
                    yield operand


def collect_figures(docs_dir: Path) -> list[Figure]:
    """The rows of every measured-figure table in ``docs_dir/*.md``."""
    out = []
    for path in sorted(docs_dir.glob("*.md")):
        lines = path.read_text().splitlines()
        i = 0
        fenced = False
        while i < len(lines):
            if lines[i].lstrip().startswith("```"):
                fenced = not fenced                 # an example in a code block is not a table
            if fenced or not HEADER.match(lines[i]):
                i += 1
                continue
            i += 2                                  # header and |---| row
            while i < len(lines) and lines[i].startswith("|"):
                cells = [c.strip().strip("`").strip() for c in lines[i].strip().strip("|").split("|")]
                where = f"{path.name}:{i + 1}"
                if len(cells) < 5:
                    raise AssertionError(f"{where}: a figure row needs key | measured | bound | kind | test | what")
                try:
                    measured, value = float(cells[1]), float(cells[2])
                except ValueError:
                    raise AssertionError(f"{where}: measured and bound must be plain numbers, not "
                                         f"{cells[1]!r}, {cells[2]!r}") from None
                out.append(Figure(cells[0], measured, value, cells[3], cells[4], path.name, i + 1))
                i += 1
    return out


def problems(bounds: list[Bound], figures: list[Figure]) -> list[str]:
    """Everything that makes the docs and the tests disagree."""
    out = []
    by_key: dict[str, Figure] = {}
    for f in figures:
        if f.key in by_key:
            out.append(f"{f.doc}:{f.line}: figure {f.key!r} is also in {by_key[f.key].doc}:{by_key[f.key].line}")
        by_key[f.key] = f
        if f.kind not in KINDS:
            out.append(f"{f.doc}:{f.line}: figure {f.key!r}: kind {f.kind!r} is not one of {KINDS}")
    cited = set()
    for b in bounds:
        where = f"{b.file}:{b.line}"
        f = by_key.get(b.key)
        if f is None:
            out.append(f"{where}: bound {b.key!r} cites a figure that no docs table has")
            continue
        cited.add((b.key, b.file))
        for name, mine, theirs in (("measured figure", b.measured, f.measured), ("bound", b.value, f.bound)):
            if abs(mine - theirs) > 1e-9 * max(abs(mine), abs(theirs)):
                out.append(f"{where}: {b.key!r}: {name} {mine:g} in the test, {theirs:g} in {f.doc}:{f.line}")
        if b.kind != f.kind:
            out.append(f"{where}: {b.key!r}: kind {b.kind!r} in the test, {f.kind!r} in {f.doc}:{f.line}")
        if b.file != f.test:
            out.append(f"{where}: {b.key!r}: {f.doc}:{f.line} says the test is in {f.test}")
        why = violation(b.key, b.value, b.measured, b.kind)
        if why:
            out.append(f"{where}: {why}")
    for f in figures:
        if (f.key, f.test) not in cited:
            out.append(f"{f.doc}:{f.line}: figure {f.key!r} is cited by no bound() in {f.test}")
    return out


# ---------------------------------------------------------------- the suite


def test_every_bound_is_documented_and_within_3x_of_its_figure():
    bounds, _ = collect_bounds(ROOT / "tests")
    figures = collect_figures(ROOT / "docs")
    assert bounds and figures
    found = problems(bounds, figures)
    assert not found, "\n".join(found)


def test_no_bare_float_tolerance_in_an_assertion():
    _, bare = collect_bounds(ROOT / "tests")
    assert not bare, "tolerances written as bare literals (declare them with evidence.bound):\n" + "\n".join(bare)


# ---------------------------------------------------------- the checker's own


def _tree(tmp_path, test_src, doc_rows):
    (tmp_path / "tests").mkdir()
    (tmp_path / "docs").mkdir()
    (tmp_path / "tests" / "test_x.py").write_text(test_src)
    (tmp_path / "docs" / "x.md").write_text(
        "# X\n\n| key | measured | bound | kind | test | what |\n|---|---|---|---|---|---|\n"
        + "".join(f"| {r} |\n" for r in doc_rows) + "\nmore text\n")
    bounds, bare = collect_bounds(tmp_path / "tests")
    return problems(bounds, collect_figures(tmp_path / "docs")), bare


SRC = 'from evidence import bound\nTOL = bound("x.err", {v}, measured=1.16e-2)\n\ndef test():\n    assert 0.01 < TOL\n'


def test_checker_accepts_an_honest_pair(tmp_path):
    found, bare = _tree(tmp_path, SRC.format(v="3.4e-2"), ["x.err | 1.16e-2 | 3.4e-2 | error | test_x.py | R"])
    assert found == []
    assert bare == ["test_x.py:5: assert 0.01 < TOL"]


def test_checker_catches_a_loosened_bound(tmp_path):
    found, _ = _tree(tmp_path, SRC.format(v="0.05"), ["x.err | 1.16e-2 | 0.05 | error | test_x.py | R"])
    assert found == ["test_x.py:2: x.err: bound 0.05 is more than 3x the measured figure 0.0116 (at most 0.0348)"]


def test_checker_catches_a_test_loosened_behind_the_docs_back(tmp_path):
    found, _ = _tree(tmp_path, SRC.format(v="3.45e-2"), ["x.err | 1.16e-2 | 3.4e-2 | error | test_x.py | R"])
    assert len(found) == 1 and re.match(r"test_x.py:2: 'x.err': bound 0.0345 in the test, 0.034 in x.md:\d", found[0])


def test_checker_catches_a_missing_and_a_stale_figure(tmp_path):
    found, _ = _tree(tmp_path, SRC.format(v="3.4e-2"), ["y.err | 1e-3 | 3e-3 | error | test_x.py | other"])
    assert found == ["test_x.py:2: bound 'x.err' cites a figure that no docs table has",
                     "x.md:5: figure 'y.err' is cited by no bound() in test_x.py"]


@pytest.mark.parametrize("value, measured, kind, message", [
    (1e-12, 1e-15, "error", None),                       # round-off level for an exact identity
    (1e-11, 1e-15, "error", "more than 3x"),
    (1e-3, 2e-3, "error", "exceeds the bound"),
    (10, 8, "count", None),
    (13, 8, "count", "looser than"),
    (0.05, 0.1215, "floor", None),
    (0.04, 0.1215, "floor", "more than 3x below"),
    (0.2, 0.1215, "floor", "below the floor"),
])
def test_rule_of_each_kind(value, measured, kind, message):
    why = violation("k", value, measured, kind)
    assert (why is None) if message is None else (message in why), why
