"""The pipeline's layering (pyproject.toml, [tool.importlinter]): kept by the source, and broken
by an import that runs back up; no import cycle between any two modules. And issue 16's "one
house": no function in planner/ over MAX_FUNCTION_LINES lines unless a ``# long: <reason>``
comment at its head says why."""

import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(cwd: Path, pythonpath: Path) -> subprocess.CompletedProcess:
    if not LINT.exists():
        pytest.skip(f"{LINT} is missing: install the test extras (scripts/setup test)")
    env = {"PYTHONPATH": str(pythonpath), "PATH": "/usr/bin:/bin", "HOME": str(cwd)}
    return subprocess.run([str(LINT), "--no-cache"], cwd=cwd, env=env, capture_output=True, text=True)


def test_the_stages_import_only_the_stages_before_them():
    proc = _lint(ROOT, ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "2 kept, 0 broken" in proc.stdout


@pytest.mark.parametrize("module, line, broken", [
    ("slicing/_upward.py", "import planner.runtime.stage\n", "planner.slicing is not allowed to import planner.runtime"),
    ("thermal/_upward.py", "from planner.ocp import stackwindow\n", "planner.thermal is not allowed to import planner.ocp"),
    ("tracking_extra.py", "import planner.thermal.stack\n", "The base modules import no stage BROKEN"),
])
def test_an_import_that_runs_back_up_breaks_the_contract(tmp_path, module, line, broken):
    shutil.copytree(ROOT / "planner", tmp_path / "planner", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    (tmp_path / "planner" / module).write_text(line)
    if module == "tracking_extra.py":  # a base module: one the second contract names
        tracking = tmp_path / "planner" / "tracking.py"
        tracking.write_text(tracking.read_text() + "\nfrom planner import tracking_extra  # noqa\n")
    proc = _lint(tmp_path, tmp_path)
    assert proc.returncode != 0
    assert broken in proc.stdout, proc.stdout


# Every import of the package (at the top of a module or inside a function) as a graph, by
# grimp (import-linter's own), and its strongly connected components of more than one module.
_CYCLES = """
import sys, grimp
graph = grimp.build_graph("planner", cache_dir=None)
adj = {m: sorted(graph.find_modules_directly_imported_by(m)) for m in sorted(graph.modules)}
index, low, stack, on, cycles = {}, {}, [], set(), []
sys.setrecursionlimit(10000)
def visit(v):
    index[v] = low[v] = len(index)
    stack.append(v)
    on.add(v)
    for w in adj[v]:
        if w not in index:
            visit(w)
            low[v] = min(low[v], low[w])
        elif w in on:
            low[v] = min(low[v], index[w])
    if low[v] == index[v]:
        comp = []
        while not comp or comp[-1] != v:
            comp.append(stack.pop())
            on.discard(comp[-1])
        if len(comp) > 1:
            cycles.append(" <-> ".join(sorted(comp)))
for m in adj:
    if m not in index:
        visit(m)
print("\\n".join(cycles))
"""


def import_cycles(pythonpath: Path) -> list[str]:
    """The import cycles among the modules of the ``planner`` found on ``pythonpath``."""
    proc = subprocess.run([sys.executable, "-c", _CYCLES], env={"PYTHONPATH": str(pythonpath), "PATH": "/usr/bin:/bin"},
                          cwd=pythonpath, capture_output=True, text=True)  # cwd: -c puts it first on sys.path
    assert proc.returncode == 0, proc.stderr
    return [line for line in proc.stdout.splitlines() if line]


def test_no_module_imports_one_that_imports_it_back():
    assert import_cycles(ROOT) == []


def test_an_import_cycle_is_named(tmp_path):
    shutil.copytree(ROOT / "planner", tmp_path / "planner", ignore=shutil.ignore_patterns("__pycache__"))
    (tmp_path / "planner" / "ocp" / "_back.py").write_text("from planner.ocp import problem  # noqa\n")
    problem = tmp_path / "planner" / "ocp" / "problem.py"
    problem.write_text(problem.read_text() + "\n\ndef _late():\n    from planner.ocp import _back  # noqa\n")
    assert import_cycles(tmp_path) == ["planner.ocp._back <-> planner.ocp.problem"]


MAX_FUNCTION_LINES = 80
# Functions being split on other branches (file, qualified name): none now.
SPLIT_ELSEWHERE: set[tuple[str, str]] = set()
_LONG = re.compile(r"#\s*long:\s*\S")


def _functions(tree: ast.AST, prefix: str = ""):
    """(qualified name, node) of every function and method in ``tree``, nested ones included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            name = prefix + node.name
            if not isinstance(node, ast.ClassDef):
                yield name, node
            yield from _functions(node, name + ".")
        else:
            yield from _functions(node, prefix)


def _says_why(node: ast.AST, lines: list[str]) -> bool:
    """A ``# long: <reason>`` on the line right above the function (above its decorators), or on
    the first line of its body (before or on its first statement)."""
    head = min([node.lineno] + [d.lineno for d in node.decorator_list])
    first = node.body[0].lineno
    candidates = [head - 1, first - 1, first]  # 1-based line numbers
    return any(1 <= i <= len(lines) and _LONG.search(lines[i - 1]) for i in candidates)


def long_functions(root: Path) -> list[str]:
    """``file:function:length`` of each function under ``root``/planner longer than
    MAX_FUNCTION_LINES (ast: end_lineno - lineno + 1) without a reason, SPLIT_ELSEWHERE aside."""
    out = []
    for path in sorted((root / "planner").rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        text = path.read_text(encoding="utf-8")
        lines = text.splitlines()
        for name, node in _functions(ast.parse(text)):
            length = node.end_lineno - node.lineno + 1
            if length > MAX_FUNCTION_LINES and (rel, name) not in SPLIT_ELSEWHERE and not _says_why(node, lines):
                out.append(f"{rel}:{name}:{length}")
    return out


def test_no_function_is_longer_than_80_lines_without_a_reason():
    offenders = long_functions(ROOT)
    assert not offenders, (f"functions over {MAX_FUNCTION_LINES} lines (split them, or say why not with a "
                           "'# long: <reason>' comment at their head):\n" + "\n".join(offenders))


def test_a_long_function_is_named_unless_it_says_why(tmp_path):
    def body(indent: str, n: int = MAX_FUNCTION_LINES) -> str:
        return "".join(f"{indent}x{i} = {i}\n" for i in range(n))

    (tmp_path / "planner" / "sub").mkdir(parents=True)
    (tmp_path / "planner" / "sub" / "mod.py").write_text(
        f"class K:\n    def too_long(self):\n{body(' ' * 8)}\n"
        f"    # long: a recipe that reads best top to bottom\n    def kept(self):\n{body(' ' * 8)}\n"
        f"def also_kept():\n    # long: a numba kernel\n{body(' ' * 4)}\n"
        f"@staticmethod\ndef fits():\n{body(' ' * 4, MAX_FUNCTION_LINES - 1)}"
    )
    assert long_functions(tmp_path) == [f"planner/sub/mod.py:K.too_long:{MAX_FUNCTION_LINES + 1}"]
