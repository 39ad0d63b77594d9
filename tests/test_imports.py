"""The import graph: every arrow points from a later stage to an earlier one (no cycles)."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# plumbing and the model first, then SAC (collect.py's algorithm), then the stages in order
# (import_data.py: collect.py's format filled from the authors' files)
ORDER = ["plumbing", "model", "sac", "collect", "import_data", "pretrain", "finetune", "continual",
         "analyze", "bench"]


def project_imports(path: Path) -> set[str]:
    """The project modules `path` imports anywhere (also inside functions)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    return names & set(ORDER)


def test_no_module_imports_a_later_stage():
    assert {p.stem for p in ROOT.glob("*.py")} == set(ORDER)   # a new module takes its place here
    for i, name in enumerate(ORDER):
        later = project_imports(ROOT / f"{name}.py") & set(ORDER[i:])
        assert not later, f"{name}.py imports {sorted(later)}: a later stage or itself"
