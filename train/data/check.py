"""`hafmat check-data DIR`: decode every file of a dataset and list every problem at once.

Training finds a file that is corrupt past its header only when the loader decodes it, maybe days
into a run. `check_dataset` does what the loader would do to every file of every split (header,
full decode, shape, finite values in [0, 1], a binary mask) plus the environment maps, and
collects the problems instead of stopping at the first, so a copied dataset can be checked
before a long run.
"""

from __future__ import annotations

import concurrent.futures
import os
from pathlib import Path

from hafmat_jax import io, schema
from hafmat_jax.errors import InputError
from train.console import Console
from train.data import reader

#: Without a terminal, one progress line per this many files.
PROGRESS_EVERY = 500

# Every sample needs these; relit images and guidance maps are checked where present.
_REQUIRED = {name: ("", name) for name in (schema.IMAGE, schema.MASK, *schema.MAP_NAMES)}
_OPTIONAL = {
    **{schema.relit_name(n): ("", schema.relit_name(n)) for n in schema.RELIT_NAMES},
    **{name: (schema.GUIDANCE_DIR, name) for name in schema.GUIDANCE_FILES},
}


def _check_file(name: str, path: str, resolution: int) -> str | None:
    """The problem with one map file (as the training loader would find it), or None."""
    try:
        header = io.read_header(path)
        if (header.height, header.width) != (resolution, resolution):
            return (
                f"{path}: size {header.height} x {header.width}, expected {resolution} x "
                f"{resolution} (meta.json resolution)"
            )
        channels = schema.FILE_CHANNELS[name]
        if header.channels != channels:
            return f"{path}: {header.channels} channels, expected {channels} for {name}"
        array = reader._check_pixels(path, reader._decode(path), resolution, channels)
        if name == schema.MASK:
            reader._binary_mask(path, array)
    except InputError as e:
        return str(e)
    return None


def _check_envmap(path: Path) -> str | None:
    try:
        io.read_exr(path)  # refuses NaN/inf pixels and unreadable files
    except InputError as e:
        return str(e)
    return None


def _files_to_check(root: Path, meta: dict, problems: list[str]) -> list[tuple[str, str]]:
    """(map name, path) of every file of every split; missing folders and files are problems."""
    files: list[tuple[str, str]] = []
    for split, subjects in meta["splits"].items():
        for subject in subjects:
            subject_dir = root / split / subject
            if not subject_dir.is_dir():
                problems.append(f"{subject_dir}: missing, but listed in meta.json splits.{split}")
                continue
            with os.scandir(subject_dir) as entries:
                views = sorted(entry.path for entry in entries if entry.is_dir())
            if not views:
                problems.append(f"{subject_dir}: holds no view folders")
            for view in views:
                required, missing = reader._find_files(view, _REQUIRED)
                for name in missing:
                    problems.append(f"{os.path.join(view, name)}.png: missing (no .png or .exr)")
                optional, _ = reader._find_files(view, _OPTIONAL)
                files.extend({**required, **optional}.items())
    return files


def check_dataset(
    root,
    *,
    console: Console | None = None,
    progress: bool = True,
    every: int = PROGRESS_EVERY,
    workers: int | None = None,
) -> tuple[int, list[str]]:
    """Decode every file of a dataset; return how many were checked and every problem found.

    Args:
        root: the dataset folder (layout of docs/data.md#dataset-layout).
        console: where progress goes (a bar on a terminal, else a plain line every `every` files).
        progress: report progress at all.
        every: files between plain progress lines.
        workers: decoding threads (default: min(8, CPU count)).

    Returns:
        (files checked, problems): each problem one line naming the file; empty when clean.
    """
    console = console or Console()
    root = Path(root)
    try:
        meta = reader.read_meta(root, console)
    except InputError as e:
        return 0, [str(e)]
    problems: list[str] = []
    for name in schema.ENVMAP_NAMES:
        problem = _check_envmap(root / meta["envmaps"][name]["file"])
        if problem:
            problems.append(problem)
    files = _files_to_check(root, meta, problems)
    resolution = meta["resolution"]
    workers = workers or min(8, os.cpu_count() or 1)
    with (
        console.progress(len(files), "checked", "file", progress, every=every) as bar,
        concurrent.futures.ThreadPoolExecutor(workers) as pool,
    ):
        for problem in pool.map(lambda item: _check_file(item[0], item[1], resolution), files):
            if problem:
                problems.append(problem)
            bar.update(1, problems=len(problems))
    return len(files), problems
