"""The house rules of the import graph, read from the source (function-local imports included).

train -> hafmat_jax -> bsdf, the command line on top: `bsdf` imports nothing of the project,
`hafmat_jax` nothing of `train`, none of the three `bench` or `tools` (they are not shipped), and
nothing imports `train.cli` except `train/__main__.py`.
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("bsdf", "hafmat_jax", "train")


def _package_of(path: pathlib.Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])


def _imports(path: pathlib.Path, package: str) -> set[str]:
    """Every module a file imports, anywhere in it (absolute names; relative ones resolved).

    Args:
        path: the source file.
        package: the dotted package the file lives in (for relative imports).
    """
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, base] if base else parts)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


def _files(package: str) -> list[pathlib.Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("bsdf", ("hafmat_jax", "train", "bench", "tools")),
        ("hafmat_jax", ("train", "bench", "tools")),
        ("train", ("bench", "tools")),  # the shipped packages need nothing that is not shipped
    ],
)
def test_lower_layers_import_nothing_above_them(package, forbidden):
    offenders = []
    for path in _files(package):
        for name in _imports(path, _package_of(path)):
            if name.split(".")[0] in forbidden:
                offenders.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not offenders, "\n".join(offenders)


def test_nothing_imports_the_command_line():
    offenders = []
    for package in PACKAGES:
        for path in _files(package):
            if path.relative_to(ROOT).as_posix() in ("train/cli.py", "train/__main__.py"):
                continue
            if "train.cli" in _imports(path, _package_of(path)):
                offenders.append(str(path.relative_to(ROOT)))
    assert not offenders, offenders


def test_the_import_reader_sees_function_local_and_relative_imports(tmp_path):
    source = tmp_path / "probe.py"
    source.write_text("def f():\n    from train import cli\n    from . import loop\n")
    assert {"train.cli", "train.loop"} <= _imports(source, "train")
