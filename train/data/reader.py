"""Dataset reader for the layout of docs/data.md#dataset-layout: meta.json validation and `Dataset`
(shuffled, sharded, prefetched batches).

A dataset is a folder ``ROOT`` with ``meta.json``, ``envmaps/`` and one folder per split holding
``SUBJECT/VIEW/`` samples. Every map may be PNG (8 or 16 bit) or EXR and is returned as float32 in
its stored encoding (docs/conventions.md): normal (n+1)/2, diffuse sRGB, roughness / specular / sss
linear, mask {0, 1}, image and relit images sRGB, guidance maps as docs/model.md#the-network lists
them.

Validation happens in two stages so that thousands of samples open quickly:

* on construction (``validate=True``): ``meta.json`` and, for every sample, that each needed file
  exists and that its header (`hafmat_jax.io.read_header`: PNG IHDR + IEND tail, EXR header) gives
  the right size, channel count and bit depth, without decoding pixels;
* on load: the decoded pixels are finite and in [0, 1] and the mask is binary (anti-aliased edges
  allowed).

A problem is an `InputError` naming the file and the problem (on load a `BadSampleError`, which
also names the sample and keeps ``file`` and ``sample``), unless ``skip_bad=True``: then the
sample is reported once (a `warning:` line on the `train.console.Console` given) and skipped.
A sample found bad on construction leaves the dataset; one found bad while batching is replaced
by the next loadable sample in dataset order (deterministic, so every process and every resumed
run builds the same batches).

Batching and multi-host sharding: ``batch_size`` is the per-process batch. With ``shard=(i, c)``
(default ``(jax.process_index(), jax.process_count())``) the global batch is ``batch_size * c``
samples, the ``position``-th global batch of an epoch is the slice
``order[position * batch_size * c : (position + 1) * batch_size * c]`` of the epoch's permutation,
and process ``i`` takes its ``i``-th contiguous sub-slice of ``batch_size`` samples. The epoch
permutation depends only on ``(seed, epoch)``, so every process agrees on it. Batches are decoded
ahead in background threads by `train.data.prefetch.Prefetcher`.

File names, map names and channel counts come from `hafmat_jax.schema`.
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import os
import threading
from collections.abc import Generator, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple, TypeGuard

import numpy as np

from hafmat_jax import guidance, io, schema
from hafmat_jax.errors import InputError
from train.console import Console
from train.data.prefetch import Prefetcher

# Every sample has the photo, the mask and the five maps; the relit images only when asked for.
_BASE_FILES = (schema.IMAGE, schema.MASK, *schema.MAP_NAMES)
_RELIT_FILES = tuple(schema.relit_name(name) for name in schema.RELIT_NAMES)

# A mask pixel farther than MASK_SOFT_DISTANCE from both 0 and 1 is "soft"; anti-aliased edges are
# fine, a grey image is not a mask.
MASK_SOFT_DISTANCE = 0.05
MASK_MAX_SOFT_FRACTION = 0.05
# Lossy EXR codecs overshoot [0, 1] by a little; beyond this the map is wrong, not noisy.
EXR_RANGE_TOLERANCE = 1e-3


# --------------------------------------------------------------------------------------------------
# meta.json


def _is_int(value: Any) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _check_envmap(root: Path, meta_path: Path, name: str, entry: Any) -> None:
    where = f"{meta_path}: envmaps.{name}"
    if not isinstance(entry, dict):
        raise InputError(f"{where} must be an object, got {type(entry).__name__}")
    file = entry.get("file")
    if not isinstance(file, str) or not file:
        raise InputError(f"{where}.file must be a file name relative to {root}")
    for key, ok, what in (
        ("yaw_deg", _is_number, "a number"),
        ("exposure", lambda v: _is_number(v) and v >= 0, "a number >= 0"),
        ("samples", lambda v: _is_int(v) and v > 0, "an integer > 0"),
        ("seed", lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    ):
        if key in entry and not ok(entry[key]):
            raise InputError(f"{where}.{key} must be {what}, got {entry[key]!r}")
    path = root / file
    if not path.is_file():
        raise InputError(f"{path}: envmap file not found (named by {where}.file)")
    header = io.read_header(path)
    if header.format != "exr" or header.width != 2 * header.height or header.channels != 3:
        raise InputError(
            f"{path}: envmap must be an H x 2H x 3 EXR, got "
            f"{header.height} x {header.width} x {header.channels} {header.format}"
        )


def _check_vector3(meta_path: Path, where: str, value: Any) -> None:
    if not (isinstance(value, list) and len(value) == 3 and all(_is_number(v) for v in value)):
        raise InputError(f"{meta_path}: {where} must be a list of 3 numbers, got {value!r}")


#: The synthetic generator version whose priors are predicted from the photo and share an error,
#: and whose photos and relit images have cast shadows (docs/data.md, "How hard is the benchmark").
CALIBRATED_GENERATOR = 3
_OLD_GENERATORS = {
    1: "its HM/AFHR priors are degraded copies of the ground truth and nothing casts shadows",
    2: "its HM and AFHR priors have independent errors, so a plain average of the two beats "
    "either by up to 2 dB",
}
"""What an older generator's datasets lack (`generator_note`)."""


def generator_note(meta: dict) -> str | None:
    """A one-line note when `hafmat synth` wrote the dataset with an older generator, else None.

    Datasets of other origins (no "generator" entry) get no note.
    """
    generator = meta.get("generator")
    if not isinstance(generator, dict) or generator.get("name") != "hafmat synth":
        return None
    try:
        version = int(generator.get("version", 1))
    except (TypeError, ValueError):
        version = 1
    if version >= CALIBRATED_GENERATOR:
        return None
    return (
        f"this dataset was written by hafmat synth generator version {version}: "
        f"{_OLD_GENERATORS.get(version, _OLD_GENERATORS[1])}, so it is easier than "
        f"the calibrated benchmark (version {CALIBRATED_GENERATOR}); regenerate it with hafmat "
        "synth --overwrite"
    )


def read_meta(root: str | os.PathLike, console: Console | None = None) -> dict[str, Any]:
    """Read and validate ``ROOT/meta.json`` (docs/data.md#dataset-layout); extra keys are allowed.

    Checks: valid JSON object; ``format`` is "hafmat-dataset/1"; ``resolution`` a positive integer;
    ``envmaps`` names real_1..real_4 and syn, each with a ``file`` that is an H x 2H x 3 EXR under
    ROOT (and numeric ``yaw_deg`` / ``exposure`` / ``samples`` / ``seed`` where given);
    ``point_light`` (if given) has 3-vectors ``position`` and ``intensity``; ``splits`` maps split
    names to lists of distinct subject names.

    A dataset older than the calibrated generator is said so, once per dataset and console.

    Args:
        root: the dataset folder.
        console: where that note goes.

    Returns:
        The parsed meta.json.

    Raises:
        InputError: naming meta.json (or the envmap file) and the problem.
    """
    root = Path(root)
    meta_path = root / schema.META_FILE
    try:
        text = meta_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{meta_path}: not found (is {root} a hafmat dataset?)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{meta_path}: cannot read ({e})") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{meta_path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{meta_path}: must hold a JSON object, got {type(meta).__name__}")
    note = generator_note(meta)
    if note:
        (console or Console()).warn(f"{root}: {note}", once=True)
    if meta.get("format") != schema.DATASET_FORMAT:
        raise InputError(
            f"{meta_path}: format is {meta.get('format')!r}, expected {schema.DATASET_FORMAT!r}"
        )
    resolution = meta.get("resolution")
    if not (_is_int(resolution) and resolution > 0):
        raise InputError(f"{meta_path}: resolution must be a positive integer, got {resolution!r}")

    envmaps = meta.get("envmaps")
    if not isinstance(envmaps, dict):
        raise InputError(f"{meta_path}: envmaps is missing or not an object")
    missing = [name for name in schema.ENVMAP_NAMES if name not in envmaps]
    if missing:
        raise InputError(f"{meta_path}: envmaps is missing {', '.join(missing)}")
    for name in schema.ENVMAP_NAMES:
        _check_envmap(root, meta_path, name, envmaps[name])

    if "point_light" in meta:
        light = meta["point_light"]
        if not isinstance(light, dict):
            raise InputError(f"{meta_path}: point_light must be an object")
        for key in ("position", "intensity"):
            _check_vector3(meta_path, f"point_light.{key}", light.get(key))

    splits = meta.get("splits")
    if not isinstance(splits, dict):
        raise InputError(f"{meta_path}: splits is missing or not an object")
    for split, subjects in splits.items():
        if not (isinstance(subjects, list) and all(isinstance(s, str) and s for s in subjects)):
            raise InputError(f"{meta_path}: splits.{split} must be a list of subject names")
        if len(set(subjects)) != len(subjects):
            raise InputError(f"{meta_path}: splits.{split} lists a subject twice")
        if any("/" in s or "\\" in s or s in (".", "..") for s in subjects):
            raise InputError(f"{meta_path}: splits.{split} holds a name that is not a folder name")
    return meta


# --------------------------------------------------------------------------------------------------
# Samples


class Sample(NamedTuple):
    """One view of one subject (plain strings: pathlib is slow for thousands of samples).

    Attributes:
        path: the VIEW folder.
        files: map name -> the file found for it (PNG preferred when both exist).
    """

    path: str
    files: dict[str, str]


def _find_files(
    view: str, stems: Mapping[str, tuple[str, str]]
) -> tuple[dict[str, str], list[str]]:
    """The file of each map (stem ("guidance", "pnor")) in a view folder; one listdir per folder."""
    listings: dict[str, set[str]] = {}
    files, missing = {}, []
    for name, (subfolder, base) in stems.items():
        if subfolder not in listings:
            try:
                listings[subfolder] = set(os.listdir(os.path.join(view, subfolder)))
            except OSError:
                listings[subfolder] = set()
        found = next(
            (base + ext for ext in schema.MAP_EXTENSIONS if base + ext in listings[subfolder]), None
        )
        if found is None:
            missing.append(name)
        else:
            files[name] = os.path.join(view, subfolder, found)
    return files, missing


def _decode(path: str) -> np.ndarray:
    """Decode a PNG or EXR into float32 [H, W, C]; any failure is an InputError naming the file."""
    try:
        exr = path.lower().endswith(".exr")
        array = io.read_exr(path) if exr else io.read_image(path)
    except InputError:
        raise
    except Exception as e:  # a decoder error of any kind means a bad file
        raise InputError(f"{path}: cannot decode ({type(e).__name__}: {e})") from None
    array = np.asarray(array, dtype=np.float32)
    return array[..., None] if array.ndim == 2 else array


def _check_pixels(path: str, array: np.ndarray, resolution: int, channels: int) -> np.ndarray:
    """Shape, finiteness and [0, 1] range of a decoded map; returns it (EXR overshoot clipped)."""
    expected = (resolution, resolution, channels)
    if array.shape != expected:
        raise InputError(f"{path}: decoded shape {array.shape}, expected {expected}")
    if not path.lower().endswith(".exr"):
        return array  # integer PNG samples scaled by their full range are always in [0, 1]
    if not np.isfinite(array).all():
        raise InputError(f"{path}: holds NaN or infinite values")
    low, high = float(array.min()), float(array.max())
    if low < -EXR_RANGE_TOLERANCE or high > 1.0 + EXR_RANGE_TOLERANCE:
        raise InputError(f"{path}: values span [{low:.4g}, {high:.4g}], expected [0, 1]")
    return np.clip(array, 0.0, 1.0)


def _binary_mask(path: str, mask: np.ndarray) -> np.ndarray:
    """A {0, 1} mask from a decoded one; refuses a map that is not mostly 0 and 1."""
    soft = np.minimum(mask, 1.0 - mask) > MASK_SOFT_DISTANCE
    fraction = float(soft.mean())
    if fraction > MASK_MAX_SOFT_FRACTION:
        raise InputError(
            f"{path}: not a binary mask ({fraction:.1%} of pixels are neither 0 nor 1)"
        )
    return (mask >= 0.5).astype(np.float32)


class BadSampleError(InputError):
    """A file of a sample failed to decode or check on load.

    Attributes:
        file: the file.
        sample: the sample's VIEW folder.
    """

    def __init__(self, message: str, file: str, sample: str):
        super().__init__(message)
        self.file = file
        self.sample = sample


# --------------------------------------------------------------------------------------------------
# The dataset


class _Planned(NamedTuple):
    epoch: int
    position: int
    indices: np.ndarray  # [B] sample indices
    valid: np.ndarray  # [B] False where the slot pads the last batch of an epoch


def _default_shard() -> tuple[int, int]:
    import jax  # imported late: reading a dataset needs no jax unless sharding is defaulted

    return jax.process_index(), jax.process_count()


class Dataset:
    """A split of a docs/data.md#dataset-layout dataset: validated samples, loading and batching.

    Args:
        root: the dataset folder (holding meta.json).
        split: the split folder to read ("train" or "test"); must be listed in meta.json splits.
        components: the guidance components to carry (names of `schema.GUIDANCE_COMPONENTS`,
            e.g. ``guidance.components_for(cfg)``). "image" is always loaded; each other component
            is loaded from ``VIEW/guidance/NAME.png|.exr`` and only then required.
        with_relit: also load the six relit images (relit_point, relit_real_1..4, relit_syn).
        skip_bad: report a bad sample once and skip it instead of raising.
        validate: check every sample's files and headers now (cheap: no pixels are decoded). With
            False only the files are located; all other problems surface on load.
        workers: threads that decode samples for prefetching (default: min(8, CPU count)).
        console: where skipped samples and other warnings are reported.

    Raises:
        InputError: naming the file or argument and the problem.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        *,
        components: Sequence[str] = (),
        with_relit: bool = False,
        skip_bad: bool = False,
        validate: bool = True,
        workers: int | None = None,
        console: Console | None = None,
    ):
        self.root = Path(root)
        self.console = console or Console()
        self.split = split
        self.skip_bad = skip_bad
        self.meta = read_meta(self.root, self.console)
        self.resolution: int = self.meta["resolution"]
        self.components = self._check_components(components)
        self.with_relit = with_relit
        # Map name -> channels, and map name -> file stem inside a view folder.
        files = [*_BASE_FILES, *(_RELIT_FILES if with_relit else ())]
        self.channels: dict[str, int] = {name: schema.FILE_CHANNELS[name] for name in files}
        stems = {name: ("", name) for name in files}
        for name in self.components:
            if name != schema.IMAGE:
                self.channels[name] = schema.FILE_CHANNELS[name]
                stems[name] = (schema.GUIDANCE_DIR, name)
        self._stems = stems
        if workers is not None and (not _is_int(workers) or workers < 1):
            raise InputError(f"workers must be a positive integer, got {workers!r}")
        self.workers = workers or min(8, os.cpu_count() or 1)

        self._bad_lock = threading.Lock()
        self._reported: set[str] = set()
        self._bad_indices: set[int] = set()
        self._prefetcher = Prefetcher(self.workers, owner=f"Dataset({str(self.root)!r})")
        self.samples: list[Sample] = self._collect(validate)

    # --- construction ---------------------------------------------------------------------------

    @staticmethod
    def _check_components(components: Sequence[str]) -> tuple[str, ...]:
        if isinstance(components, str):
            raise InputError(
                f"components must be a sequence of names, got the string {components!r}"
            )
        return guidance.check_names(components, "components")

    def _bad(self, path: str | Path, error: InputError) -> None:
        """Raise `error`, or with skip_bad report it (once per path) and return."""
        if not self.skip_bad:
            raise error
        with self._bad_lock:
            first = str(path) not in self._reported
            self._reported.add(str(path))
        if first:
            self.console.warn(f"skipping bad sample {path}: {error}")

    def _collect(self, validate: bool) -> list[Sample]:
        meta_path = self.root / schema.META_FILE
        splits = self.meta["splits"]
        if self.split not in splits:
            raise InputError(
                f"split {self.split!r} is not in {meta_path} splits (has: {', '.join(splits)})"
            )
        split_dir = self.root / self.split
        if not split_dir.is_dir():
            raise InputError(f"no samples in {split_dir} (the folder does not exist)")
        listed = sorted(splits[self.split])
        for extra in sorted(set(os.listdir(split_dir)) - set(listed)):
            if (split_dir / extra).is_dir():
                self.console.warn(
                    f"{split_dir / extra} is not listed in {meta_path} splits.{self.split}; ignored"
                )
        views: list[str] = []
        for subject in listed:
            subject_dir = split_dir / subject
            if not subject_dir.is_dir():
                self._bad(
                    subject_dir,
                    InputError(
                        f"{subject_dir}: missing, but listed in {meta_path} splits.{self.split}"
                    ),
                )
                continue
            with os.scandir(subject_dir) as entries:
                found = sorted(entry.path for entry in entries if entry.is_dir())
            if not found:
                self.console.warn(f"{subject_dir} holds no view folders")
            views.extend(found)

        def inspect(view: str) -> Sample | InputError:
            files, missing = _find_files(view, self._stems)
            try:
                if missing:
                    first = os.path.join(view, *self._stems[missing[0]])
                    more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
                    raise InputError(f"{first}.png: missing (no .png or .exr){more}")
                if validate:
                    self._check_headers(files)
            except InputError as e:
                return e
            return Sample(view, files)

        # Threads overlap the file system's latency; results (and warnings) stay in order.
        with concurrent.futures.ThreadPoolExecutor(max(8, self.workers)) as pool:
            inspected = list(pool.map(inspect, views))
        samples = []
        for view, result in zip(views, inspected):
            if isinstance(result, InputError):
                self._bad(view, result)
            else:
                samples.append(result)
        if not samples:
            raise InputError(f"no samples in {split_dir}")
        if len(samples) < len(views):
            self.console.warn(f"using {len(samples)} of {len(views)} samples in {split_dir}")
        return samples

    def _check_headers(self, files: Mapping[str, str]) -> None:
        for name, path in files.items():
            header = io.read_header(path)
            size = (header.height, header.width)
            if size != (self.resolution, self.resolution):
                raise InputError(
                    f"{path}: size {size[0]} x {size[1]}, expected {self.resolution} x "
                    f"{self.resolution} (meta.json resolution)"
                )
            if header.channels != self.channels[name]:
                raise InputError(
                    f"{path}: {header.channels} channels, expected {self.channels[name]} for {name}"
                )

    # --- samples --------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.samples)

    def __repr__(self) -> str:
        return (
            f"Dataset({str(self.root)!r}, split={self.split!r}, samples={len(self)}, "
            f"resolution={self.resolution}, components={self.components}, "
            f"with_relit={self.with_relit})"
        )

    def load(self, index: int) -> dict[str, Any]:
        """Decode and check one sample.

        Args:
            index: sample number in [0, len(self)).

        Returns:
            float32 arrays in their stored encodings: image [H, W, 3], mask [H, W, 1] in {0, 1},
            normal [H, W, 3], diffuse [H, W, 3], roughness / specular / sss [H, W, 1], each
            requested guidance component by name (e.g. "pnor" [H, W, 3]), relit_* [H, W, 3] when
            ``with_relit``; and "path", the VIEW folder as a string.

        Raises:
            InputError: naming the file, for an undecodable file, a wrong shape, values outside
                [0, 1], NaN/inf, or a mask that is not binary (regardless of skip_bad: batching
                applies skip_bad).
        """
        sample = self.samples[index]
        out: dict[str, Any] = {}
        for name, channels in self.channels.items():
            path = sample.files[name]
            try:
                array = _check_pixels(path, _decode(path), self.resolution, channels)
                out[name] = _binary_mask(path, array) if name == schema.MASK else array
            except InputError as e:
                sample_name = os.path.relpath(sample.path, self.root)
                raise BadSampleError(f"{e} (sample {sample_name})", path, sample.path) from None
        out["path"] = sample.path
        return out

    def _load_or_substitute(self, index: int) -> dict[str, Any]:
        """load(index); with skip_bad a bad sample is replaced by the next loadable one in order."""
        for offset in range(len(self)):
            candidate = (index + offset) % len(self)
            if candidate in self._bad_indices:
                continue
            try:
                return self.load(candidate)
            except InputError as e:
                self._bad(self.samples[candidate].path, e)  # raises unless skip_bad
                with self._bad_lock:
                    self._bad_indices.add(candidate)
        raise InputError(f"no loadable samples in {self.root / self.split}")

    def envmap(self, name: str) -> np.ndarray:
        """The stored environment map ``name`` (real_1..4, syn) as linear float32 [H, 2H, 3].

        Its settings (yaw_deg, exposure, samples, seed) are ``self.meta["envmaps"][name]``.
        """
        if name not in schema.ENVMAP_NAMES:
            known = ", ".join(schema.ENVMAP_NAMES)
            raise InputError(f"envmap: unknown name {name!r} (known: {known})")
        return io.read_exr(self.root / self.meta["envmaps"][name]["file"])

    # --- batching -------------------------------------------------------------------------------

    @staticmethod
    def _check_shard(shard: tuple[int, int] | None) -> tuple[int, int]:
        if shard is None:
            return _default_shard()
        if not (
            isinstance(shard, tuple | list)
            and len(shard) == 2
            and all(_is_int(v) for v in shard)
            and 0 <= shard[0] < shard[1]
        ):
            raise InputError(f"shard must be (index, count) with 0 <= index < count, got {shard!r}")
        return int(shard[0]), int(shard[1])

    def epoch_order(self, seed: int, epoch: int) -> np.ndarray:
        """The permutation of sample indices for an epoch: a function of (seed, epoch) only.

        Returns:
            int64 [len(self)].
        """
        for name, value in (("seed", seed), ("epoch", epoch)):
            if not (_is_int(value) or isinstance(value, np.integer)) or value < 0:
                raise InputError(f"{name} must be an integer >= 0, got {value!r}")
        return np.random.default_rng([int(seed), int(epoch)]).permutation(len(self))

    def epoch_batches(
        self, batch_size: int, *, drop_last: bool = True, shard: tuple[int, int] | None = None
    ) -> int:
        """Number of batches per epoch (the same on every process).

        A global batch holds ``batch_size * count`` samples (``shard = (index, count)``).

        Args:
            batch_size: samples per process per batch.
            drop_last: drop an incomplete last global batch (else pad it, see `batches`).
            shard: (process index, process count); default from jax.

        Returns:
            ``len // (batch_size * count)``, or the ceiling of it without drop_last.
        """
        if not _is_int(batch_size) or batch_size < 1:
            raise InputError(f"batch_size must be a positive integer, got {batch_size!r}")
        global_size = batch_size * self._check_shard(shard)[1]
        if drop_last:
            return len(self) // global_size
        return -(-len(self) // global_size)

    def _epoch_plan(
        self,
        batch_size: int,
        seed: int,
        epoch: int,
        start: int,
        drop_last: bool,
        shard: tuple[int, int],
    ) -> Iterator[_Planned]:
        index, count = shard
        order = self.epoch_order(seed, epoch)
        global_size = batch_size * count
        for position in range(
            start, self.epoch_batches(batch_size, drop_last=drop_last, shard=shard)
        ):
            slots = position * global_size + index * batch_size + np.arange(batch_size)
            # Slots past the end wrap to the epoch's start so every process keeps full batches.
            yield _Planned(epoch, position, order[slots % len(self)], slots < len(self))

    def _assemble(self, planned: _Planned, samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
        batch: dict[str, Any] = {
            name: np.stack([s[name] for s in samples]) for name in self.channels
        }
        batch["path"] = np.array([s["path"] for s in samples])
        batch["valid"] = planned.valid.copy()
        return batch

    def _stream(
        self, plan: Iterator[_Planned], prefetch: int
    ) -> Generator[tuple[int, int, dict], None, None]:
        """(epoch, position, batch) for each planned batch, `prefetch` batches decoded ahead."""
        stream = self._prefetcher.stream(
            plan,
            items=lambda planned: [int(i) for i in planned.indices],
            load=self._load_or_substitute,
            assemble=self._assemble,
            depth=prefetch,
        )
        try:
            for planned, batch in stream:
                yield planned.epoch, planned.position, batch
        finally:
            stream.close()  # cancels the prefetch at once, not when the stream is collected

    def batches(
        self,
        batch_size: int,
        *,
        seed: int,
        epoch: int = 0,
        start: int = 0,
        drop_last: bool = True,
        prefetch: int = 2,
        shard: tuple[int, int] | None = None,
    ) -> Generator[dict[str, Any], None, None]:
        """This process's batches of one epoch, in the epoch's shuffled order.

        Args:
            batch_size: samples per batch on this process (the global batch is batch_size * count).
            seed: shuffling seed; the order depends only on (seed, epoch).
            epoch: epoch number.
            start: batches of this epoch already consumed (resume point, 0 <= start <= total).
            drop_last: drop an incomplete last global batch; without it the last batch is filled
                with samples from the epoch's start, marked ``valid=False``.
            prefetch: batches decoded ahead in background threads (0: decode in the caller).
            shard: (process index, process count); default (jax.process_index(), process_count()).

        Returns:
            An iterator of dicts: every map of `load` stacked to [B, H, W, C] float32, "path"
            (str [B]) and "valid" (bool [B]). Closing it cancels the prefetch.
        """
        # Arguments are checked here, before the first next(): this is not a generator function.
        shard = self._check_shard(shard)
        total = self.epoch_batches(batch_size, drop_last=drop_last, shard=shard)
        if not _is_int(start) or not 0 <= start <= total:
            raise InputError(f"start must be in [0, {total}] (batches per epoch), got {start!r}")
        _check_prefetch(prefetch)
        self.epoch_order(seed, epoch)  # checks seed and epoch
        plan = self._epoch_plan(batch_size, seed, epoch, start, drop_last, shard)
        return _batches_only(self._stream(plan, prefetch))

    # --- lifetime -------------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the prefetch threads, cancelling pending loads (`load` still works)."""
        self._prefetcher.close()

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def _check_prefetch(prefetch: int) -> None:
    if not _is_int(prefetch) or prefetch < 0:
        raise InputError(f"prefetch must be an integer >= 0, got {prefetch!r}")


def _batches_only(
    stream: Generator[tuple[int, int, dict], None, None],
) -> Generator[dict[str, Any], None, None]:
    try:
        for _, _, batch in stream:
            yield batch
    finally:
        stream.close()  # cancels the prefetch at once, not when the stream is collected


def iterate(
    dataset: Dataset,
    batch_size: int,
    seed: int,
    start_epoch: int = 0,
    start_position: int = 0,
    *,
    end_epoch: int | None = None,
    drop_last: bool = True,
    prefetch: int = 2,
    shard: tuple[int, int] | None = None,
) -> Generator[tuple[int, int, dict[str, Any]], None, None]:
    """Batches across epochs, prefetching over epoch boundaries, for a training loop.

    ``position`` is the batch's index within its epoch, so after consuming ``(epoch, position,
    batch)`` a run resumes with ``iterate(..., start_epoch=epoch, start_position=position + 1)``
    and gets exactly the batches it would have seen next (a position equal to the number of
    batches per epoch rolls over to the next epoch).

    Args:
        dataset: the `Dataset`.
        batch_size: samples per process per batch.
        seed: shuffling seed.
        start_epoch: first epoch.
        start_position: batches of ``start_epoch`` already consumed.
        end_epoch: stop before this epoch (None: never stop).
        drop_last, prefetch, shard: as in `Dataset.batches`.

    Returns:
        An endless (or up to end_epoch) iterator of (epoch, position, batch), batch as in
        `Dataset.batches`.
    """
    shard = dataset._check_shard(shard)
    total = dataset.epoch_batches(batch_size, drop_last=drop_last, shard=shard)
    if total == 0:
        raise InputError(
            f"batch_size {batch_size} x {shard[1]} processes is more than the {len(dataset)} "
            f"samples in {dataset.root / dataset.split}"
        )
    if not _is_int(start_position) or not 0 <= start_position <= total:
        raise InputError(f"start_position must be in [0, {total}], got {start_position!r}")
    if not _is_int(start_epoch) or start_epoch < 0:
        raise InputError(f"start_epoch must be an integer >= 0, got {start_epoch!r}")
    if end_epoch is not None and not _is_int(end_epoch):
        raise InputError(f"end_epoch must be an integer or None, got {end_epoch!r}")
    _check_prefetch(prefetch)
    dataset.epoch_order(seed, start_epoch)  # checks seed

    def plan() -> Iterator[_Planned]:
        epoch, position = start_epoch, start_position
        if position == total:
            epoch, position = epoch + 1, 0
        while end_epoch is None or epoch < end_epoch:
            yield from dataset._epoch_plan(batch_size, seed, epoch, position, drop_last, shard)
            epoch, position = epoch + 1, 0

    return dataset._stream(plan(), prefetch)
