"""The package's import graph: layered (no upward import, hence no cycle) and no module reaches
into another module's private names. docs/architecture.md describes the same layers."""

import ast
from pathlib import Path

import jaxcrack

PKG = Path(jaxcrack.__file__).parent

# Every module of the package, lowest layer first. A module may import only modules listed
# before it (lazy imports inside functions included). A new module must be placed here.
LAYERS = [
    # checks, version, geometry, parameters, options, the event schema
    ["_checks", "_version", "lattice", "params", "options", "schema"],
    # physics: disorder, energy, closed forms, observables, preconditioner, flip rule
    ["disorder", "mechanics", "analytic", "observables", "precond", "flip_rule"],
    # the solver contract, line searches and minimisers
    ["contract", "linesearch", "lbfgs", "newton", "blockchol", "adapters"],
    # the registry, implicit differentiation, relax
    ["solvers", "implicit", "relaxation"],
    # the jitted step, results, initial conditions
    ["step", "results", "initial", "lanes", "machine"],
    # the driver and the sensitivities
    ["invasion", "sensitivity"],
    # files, run directories, run loop, figures, observed runs and their calibration
    [
        "files",
        "checkpoints",
        "rundir",
        "runloop",
        "drawing",
        "plot",
        "observation",
        "teacher_forcing",
        "calibrate",
    ],
    # configuration, sweeps, command line
    [
        "config",
        "sweep_spec",
        "sweep_dirs",
        "sweep_summary",
        "sweep",
        "cli_parser",
        "cli_output",
        "cli",
    ],
]
ORDER = [m for layer in LAYERS for m in layer]


def _modules():
    return sorted(p.stem for p in PKG.glob("*.py") if p.stem != "__init__")


def _package_imports(tree):
    """``(line, target module, imported names)`` for every import of a package module."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1 and node.module:
                out.append((node.lineno, node.module.split(".")[0], [a.name for a in node.names]))
            elif node.level == 1:  # from . import x, y
                for a in node.names:
                    out.append((node.lineno, a.name, []))
            elif node.level == 0 and node.module and node.module.startswith("jaxcrack"):
                parts = node.module.split(".")
                if len(parts) > 1:
                    out.append((node.lineno, parts[1], [a.name for a in node.names]))
                else:
                    for a in node.names:
                        out.append((node.lineno, a.name, []))
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] == "jaxcrack" and len(parts) > 1:
                    out.append((node.lineno, parts[1], []))
    return out


def _module_aliases(tree, modules):
    """Names bound to package modules (``from . import io as jio`` binds ``jio``)."""
    names = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1 and not node.module:
            for a in node.names:
                if a.name in modules:
                    names[a.asname or a.name] = a.name
    return names


def test_every_module_is_placed_in_a_layer():
    assert sorted(ORDER) == _modules(), (
        "modules missing from LAYERS: "
        f"{sorted(set(_modules()) - set(ORDER))}; listed but absent: "
        f"{sorted(set(ORDER) - set(_modules()))}"
    )


def test_no_upward_import_and_no_cycle():
    rank = {m: k for k, m in enumerate(ORDER)}
    bad = []
    for mod in _modules():
        tree = ast.parse((PKG / f"{mod}.py").read_text())
        for line, target, _ in _package_imports(tree):
            if target in ("__version__",):
                continue
            assert target in rank, f"{mod}.py:{line} imports unknown module {target!r}"
            if rank[target] >= rank[mod]:
                bad.append(f"{mod}.py:{line} imports {target} (not below it)")
    assert not bad, "\n".join(bad)


def test_no_cross_module_private_import():
    modules = set(_modules())
    bad = []
    for mod in sorted(modules):
        tree = ast.parse((PKG / f"{mod}.py").read_text())
        for line, target, names in _package_imports(tree):
            for n in names:
                if n.startswith("_") and not n.startswith("__"):
                    bad.append(f"{mod}.py:{line} imports {target}.{n}")
        aliases = _module_aliases(tree, modules)
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
            ):
                bad.append(f"{mod}.py:{node.lineno} uses {aliases[node.value.id]}.{node.attr}")
    assert not bad, "\n".join(bad)


def test_no_module_shadows_a_public_function_or_the_standard_library():
    import sys

    stdlib = set(sys.stdlib_module_names)
    for mod in _modules():
        assert mod not in stdlib, f"jaxcrack.{mod} shadows the standard library's {mod}"
    for name in jaxcrack.__all__:
        obj = getattr(jaxcrack, name)
        if callable(obj) and not isinstance(obj, type):
            assert name not in _modules(), f"jaxcrack.{name} is a function and a module"


def test_modules_are_short():
    lines = {m: len((PKG / f"{m}.py").read_text().splitlines()) for m in _modules()}
    long = {m: n for m, n in lines.items() if n > 650}
    assert not long, f"modules over 650 lines: {long}"
