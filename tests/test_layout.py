"""The package's layout: dependencies one way, no import circle, no import hidden in a function."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "relloc"
# each layer may import only from itself and the layers before it
LAYERS = (
    ("relloc.settings", "relloc.geometry", "relloc.progress", "relloc.interrupts", "relloc.workers"),
    ("relloc.io",),
    ("relloc.odometry",),
    ("relloc.filter",),
    ("relloc.smoother",),
    ("relloc.sim",),
    ("relloc.evaluation",),
    ("relloc.pipeline", "relloc.fleet_pipeline"),
    ("relloc.studies",),
    ("relloc.cli", "relloc.__init__", "relloc.__main__"),
)


def modules() -> dict[str, ast.Module]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        name = ".".join(("relloc",) + path.relative_to(PACKAGE).with_suffix("").parts)
        out[name.removesuffix(".__init__") if path.name == "__init__.py" and name != "relloc.__init__" else name] = (
            ast.parse(path.read_text(), str(path)))
    return out


def layer(module: str) -> int:
    for i, prefixes in enumerate(LAYERS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return i
    raise AssertionError(f"{module} is in no layer of tests/test_layout.py")


def relloc_imports(tree: ast.Module, top_level_only: bool):
    """(line, imported relloc module) of a module's imports."""
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("relloc"):
            for alias in node.names:  # `from relloc.filter import polar` imports relloc.filter.polar
                sub = f"{node.module}.{alias.name}"
                yield node.lineno, sub if sub in MODULES else node.module
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("relloc"):
                    yield node.lineno, alias.name


MODULES = modules()


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_go_down_the_layers(name):
    for line, target in relloc_imports(MODULES[name], top_level_only=False):
        assert layer(target) <= layer(name), f"{name}:{line} imports {target}, a layer above it"


def test_no_import_circle():
    graph = {name: {t for _, t in relloc_imports(tree, top_level_only=False) if t in MODULES and t != name}
             for name, tree in MODULES.items()}
    state = {}

    def visit(node, path):
        if state.get(node) == "done":
            return
        assert state.get(node) != "open", "import circle: " + " -> ".join(path + [node])
        state[node] = "open"
        for nxt in sorted(graph[node]):
            visit(nxt, path + [node])
        state[node] = "done"

    for name in sorted(graph):
        visit(name, [])


@pytest.mark.parametrize("name", sorted(MODULES))
def test_an_import_inside_a_function_says_why(name):
    """Deferred imports are for start-up time (gtsam, numba, matplotlib, optional extras), and say so."""
    path = PACKAGE.parent / (name.replace(".", "/") + ".py")
    if not path.exists():
        path = PACKAGE.parent / name.replace(".", "/") / "__init__.py"
    lines = path.read_text().splitlines()
    for node in ast.walk(MODULES[name]):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for inner in ast.walk(node):
                if isinstance(inner, (ast.Import, ast.ImportFrom)):
                    # the comment on the import's line, or on the first of a run of deferred imports
                    run = [lines[inner.lineno - 1]] + [lines[i] for i in range(inner.lineno - 2, node.lineno - 1, -1)
                                                        if lines[i].strip().startswith(("from ", "import "))]
                    assert any("# deferred" in text or "# optional" in text for text in run), (
                        f"{path.name}:{inner.lineno}: an import inside {node.name} without a comment saying why")


def test_the_filter_and_the_smoother_know_no_importer_nor_evaluation():
    banned = ("relloc.io.mrclam", "relloc.io.bag", "relloc.evaluation", "relloc.studies", "relloc.pipeline", "relloc.sim")
    for name, tree in MODULES.items():
        if name.startswith(("relloc.filter", "relloc.smoother")):
            for line, target in relloc_imports(tree, top_level_only=False):
                assert not target.startswith(banned), f"{name}:{line} imports {target}"


HEAVY = ("gtsam", "numba", "matplotlib", "rosbags")


@pytest.mark.parametrize("args", [
    [], ["--help"], ["process", "--n-eta", "0", "log.csv", "--out", "o"], ["process", "bad.csv", "--out", "o"],
    ["filter", "bad.csv", "--out", "o"], ["simulate", "paper-single", "--out", "sim"],
])
def test_the_command_line_starts_without_gtsam_numba_or_matplotlib(tmp_path, args):
    """`relloc --help`, `relloc simulate`, a bad option or a bad log's error need none of the heavy libraries."""
    (tmp_path / "bad.csv").write_text("t,type,vehicle,v,omega,range,psi\n0,odom,1,1_0,0,,\n")
    code = ("import sys, relloc.cli, relloc\n"
            "try:\n    relloc.cli.main(sys.argv[1:]) if sys.argv[1:] else None\nexcept SystemExit:\n    pass\n"
            f"print('loaded:', *(m for m in {HEAVY!r} if m in sys.modules))")
    run = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=tmp_path)
    assert run.stdout.splitlines()[-1] == "loaded:", (run.stdout, run.stderr)
    assert ("error" in run.stderr) == ("bad.csv" in args or "0" in args), run.stderr
