"""The layout is the architecture: no module imports one above it (statically, at any
depth of its code), and the two environments never import each other."""

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "jmandril"
# Bottom to top; a module may import its own layer and those below.
LAYERS = [
    ("mdp",), ("planning",), ("irl",), ("io", "config", "stats"), ("nets", "parallel", "plotting"),
    ("maml",), ("family", "prior"), ("envs",), ("train", "tuning"), ("evaluate",), ("experiment",),
    ("report", "bench", "demo", "serve"), ("cli", "examples"),
]
LEVEL = {name: i for i, names in enumerate(LAYERS) for name in names}


def _module(path: Path) -> str:
    return ".".join(path.relative_to(SRC).with_suffix("").parts)


def _level(module: str) -> int:
    top = module.split(".")[0]
    return LEVEL[top]


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("jmandril"):
            base = node.module.removeprefix("jmandril").lstrip(".")
            if base:
                out.add(base)
            else:  # from jmandril import x, y
                out.update(a.name for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name.removeprefix("jmandril.") for a in node.names
                       if a.name.startswith("jmandril."))
    return out


def test_no_module_imports_a_layer_above_it_and_envs_stay_apart():
    files = [p for p in SRC.rglob("*.py") if p.name != "__init__.py" or p.parent != SRC]
    assert len(files) > 20
    bad = []
    for path in files:
        me = _module(path).removesuffix(".__init__")
        for other in _imports(path):
            if other in ("__version__",):
                continue
            if _level(other) > _level(me):
                bad.append(f"{me} imports {other} (layer {_level(other)} > {_level(me)})")
            parts_me, parts_other = me.split("."), other.split(".")
            if (parts_me[0] == parts_other[0] == "envs" and len(parts_me) > 1
                    and len(parts_other) > 1 and parts_me[1] != parts_other[1]):
                bad.append(f"{me} imports the other environment's {other}")
    assert not bad, "\n".join(bad)
    # Every module sits in a layer.
    assert {_module(p).split(".")[0] for p in files} <= set(LEVEL)


REPORT = ("results", "tables", "houses", "plots", "page")  # the report package, bottom to top


def test_the_report_package_imports_only_its_lower_parts():
    bad = []
    for i, name in enumerate(REPORT):
        for other in _imports(SRC / "report" / f"{name}.py"):
            part = other.removeprefix("report.")
            if other.startswith("report.") and REPORT.index(part) >= i:
                bad.append(f"report.{name} imports {other}")
    assert not bad, "\n".join(bad)
    assert {p.stem for p in (SRC / "report").glob("*.py")} == {*REPORT, "__init__"}
