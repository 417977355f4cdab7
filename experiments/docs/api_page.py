"""Writes docs/api.md, the Python API reference, from the public modules' docstrings and
signatures (every public function and class, with its docstring's first paragraph).

    .venv/bin/python experiments/docs/api_page.py            # rewrite docs/api.md
    .venv/bin/python experiments/docs/api_page.py --check    # exit 1 if it is stale

`tests/test_api_page.py` runs the check, so the page cannot drift from the code.
"""

import argparse
import importlib
import inspect
import sys
from pathlib import Path

PAGE = Path(__file__).resolve().parents[2] / "docs" / "api.md"
# The front door, bottom to top; each module's public names (its __all__, else the
# functions and classes defined in it and not starting with "_").
MODULES = ("jmandril.mdp", "jmandril.planning", "jmandril.irl", "jmandril.nets",
           "jmandril.maml", "jmandril.prior", "jmandril.envs.gym")


def _public(mod) -> list[str]:
    names = getattr(mod, "__all__", None)
    if names is None:
        names = [n for n, v in vars(mod).items() if not n.startswith("_") and (
            inspect.isfunction(v) or inspect.isclass(v)) and v.__module__ == mod.__name__]
    return [n for n in names if inspect.isfunction(getattr(mod, n)) or
            inspect.isclass(getattr(mod, n))]


def _summary(obj) -> str:
    doc = inspect.getdoc(obj) or "(no docstring)"
    return " ".join(doc.split("\n\n")[0].split())


def _signature(obj) -> str:
    try:
        sig = str(inspect.signature(obj))
    except (TypeError, ValueError):
        return ""
    return sig if len(sig) <= 160 else sig[:157] + "..."


def page() -> str:
    lines = ["# Python API", "",
             "Generated from the docstrings by `python experiments/docs/api_page.py`; "
             "`tests/test_api_page.py` fails when it is stale. `import jmandril as jm` "
             "reaches every module below (`jm.prior`, `jm.envs`, ...) and the planners' "
             "and losses' names directly (`jm.soft_value_iteration`). The public functions "
             "are plain JAX functions: wrap them in `jax.jit` (and `jax.vmap` over tasks) "
             "at the call site; the training and evaluation drivers do.", ""]
    for name in MODULES:
        mod = importlib.import_module(name)
        lines += [f"## `{name}`", "", _summary(mod), ""]
        for attr in _public(mod):
            obj = getattr(mod, attr)
            kind = "class" if inspect.isclass(obj) else "def"
            lines.append(f"- **`{attr}`** `{kind}{_signature(obj)}`: {_summary(obj)}")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/api.md is stale")
    args = parser.parse_args(argv)
    text = page()
    if args.check:
        if not PAGE.is_file() or PAGE.read_text() != text:
            print(f"{PAGE} is stale: run python experiments/docs/api_page.py", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text)
    print(f"wrote {PAGE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
