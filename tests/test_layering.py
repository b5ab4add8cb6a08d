"""The house rules of the import graph, read from the source (function-local imports included).

train -> hafmat_jax -> bsdf, the command line on top: `bsdf` imports nothing of the project,
`hafmat_jax` nothing of `train`, none of the three `bench` or `tools` (they are not shipped), and
nothing imports `train.cli` except `train/__main__.py`.

Inside `train`, the rooms (docs/architecture.md): `train.console` at the bottom, then
`train.data`, then `train.training`, then `train.experiments`; `train.synth` beside them, needing
only the console; `train.demo` and `train.cli` on top.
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
    found: set[str] = set()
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


def _room_files(room: str) -> list[pathlib.Path]:
    path = ROOT / pathlib.Path(*room.split("."))
    return [path.with_suffix(".py")] if path.with_suffix(".py").is_file() else _files(room)


@pytest.mark.parametrize(
    ("room", "forbidden"),
    [
        (
            "train.console",
            ("train.data", "train.training", "train.experiments", "train.synth", "train.demo"),
        ),
        ("train.data", ("train.training", "train.experiments", "train.synth", "train.demo")),
        ("train.synth", ("train.data", "train.training", "train.experiments", "train.demo")),
        ("train.training", ("train.experiments", "train.synth", "train.demo")),
        ("train.experiments", ("train.synth", "train.demo")),
    ],
)
def test_each_room_of_train_imports_only_the_rooms_below_it(room, forbidden):
    offenders = []
    for path in _room_files(room):
        for name in _imports(path, _package_of(path)):
            if any(name == f or name.startswith(f + ".") for f in forbidden):
                offenders.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not offenders, "\n".join(offenders)


def test_every_package_is_installed():
    """pyproject.toml lists every package (a clean `pip install -e .` finds only those)."""
    import tomllib

    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {
        _package_of(init) for package in PACKAGES for init in (ROOT / package).rglob("__init__.py")
    }
    assert found == listed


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
