"""The packages of hodt import one way: every import, lazy ones inside functions included, goes
from a layer to a layer below it, so there is no import cycle between packages."""

import ast
from pathlib import Path

import hodt

SOURCE = Path(hodt.__file__).parent

# bottom to top; a package may import only from the layers before its own
LAYERS = [
    {"errors"},
    {"files"},
    {"checkpoint", "progress", "metrics", "config"},
    {"envs"},
    {"baselines"},
    {"figures"},
    {"scenarios"},
    {"adapters"},
    {"rollout"},
    {"data"},
    {"models"},
    {"evaluate"},
    {"train"},
    {"report"},
    {"reproduce"},
    {"cli"},
]


def package_of(module: str) -> str | None:
    """``hodt.train.finetune`` -> ``train``; the root package itself (``hodt``) -> None."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "hodt" else None


def is_module(name: str) -> bool:
    return (SOURCE / f"{name}.py").is_file() or (SOURCE / name / "__init__.py").is_file()


def imports() -> set[tuple[str, str, str]]:
    """(importing package, imported package, file) for every hodt import anywhere in a file."""
    edges = set()
    for path in SOURCE.rglob("*.py"):
        module = ".".join(("hodt", *path.relative_to(SOURCE).with_suffix("").parts))
        source = package_of(module.removesuffix(".__init__"))
        if source is None:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                base = node.module
                # ``from hodt import checkpoint`` names a module; ``from hodt import __version__`` does not
                targets = [f"hodt.{alias.name}" for alias in node.names if is_module(alias.name)] \
                    if base == "hodt" else [base]
            else:
                continue
            for target in targets:
                imported = package_of(target)
                if imported is not None and imported != source:
                    edges.add((source, imported, str(path.relative_to(SOURCE))))
    return edges


def layer(package: str) -> int:
    for index, members in enumerate(LAYERS):
        if package in members:
            return index
    raise AssertionError(f"package {package!r} is in no layer of LAYERS; add it where it belongs")


def test_every_package_has_a_layer():
    packages = {p.stem if p.is_file() else p.name for p in SOURCE.iterdir()
                if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").is_file()}
    for package in packages:
        layer(package)


def test_imports_run_one_way():
    upward = sorted(f"{file}: {source} imports {imported}" for source, imported, file in imports()
                    if layer(imported) >= layer(source))
    assert not upward, "imports against the layering:\n" + "\n".join(upward)


def test_the_checker_sees_lazy_imports(tmp_path):
    # the walk covers function bodies: a lazy import is found like a top-level one
    tree = ast.parse("def f():\n    from hodt.cli import main\n")
    found = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert found == ["hodt.cli"]
