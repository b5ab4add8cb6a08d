"""Build the vendored person model in `assets/models/` from Google's mediapipe 0.10.21 wheel.

    python -m tools.build_person_models --venv /tmp/mp21   # makes that venv, runs in it
    /tmp/mp21/bin/python -m tools.build_person_models      # the same, venv already made

`hafmat_jax.person` runs on the current mediapipe (the `[photo]` extra), whose Tasks API ships no
models. The last release whose wheel ships BlazePose is 0.10.21. It pins numpy<2 and
protobuf<5, so it cannot sit beside jax 0.10: it goes into a scratch venv for this tool only
(`--venv DIR` runs `python3.11 -m venv DIR && DIR/bin/pip install mediapipe==0.10.21`, then
this file with `DIR/bin/python`). From that installed package the tool takes, checking sha256s:

- `mediapipe/modules/pose_detection/pose_detection.tflite` (the BlazePose person detector) and
  `mediapipe/modules/pose_landmark/pose_landmark_full.tflite` (BlazePose GHUM 3D, "full": 33
  keypoints, world keypoints, person mask). It adds the input-normalisation metadata the Tasks
  API reads (mean = std = 127.5 for the detector: pixels to [-1, 1]; mean 0, std 255 for the
  landmarker: to [0, 1]), written with 0.10.21's `metadata_writers` (the current release's lack
  their compiled helper), and stores the two, uncompressed and 4-byte aligned, as
  `pose_detector.tflite` + `pose_landmarks_detector.tflite` in `pose_landmarker_full.task`,
  the bundle `mediapipe.tasks.python.vision.PoseLandmarker` loads. The tool checks that every
  tensor's data (the weights) is byte-identical to the original's.
- the package's `LICENSE` (the Apache License 2.0 the wheel is released under), unchanged.

The wheel's selfie segmenter is not taken: the landmarker's own mask is better on whole bodies
(docs/person.md). The output is byte-reproducible (fixed zip timestamps, no compression):
`EXPECTED_OUTPUTS` holds the sha256 of each vendored file, and the tool says whether what it
wrote matches.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.metadata
import os
import pathlib
import subprocess
import sys
import zipfile

REQUIREMENT = "mediapipe==0.10.21"
VERSION = "0.10.21"

DETECTOR = "mediapipe/modules/pose_detection/pose_detection.tflite"
LANDMARKER = "mediapipe/modules/pose_landmark/pose_landmark_full.tflite"
SOURCE_SHA256 = {
    DETECTOR: "9ba9dd3d42efaaba86b4ff0122b06f29c4122e756b329d89dca1e297fd8f866c",
    LANDMARKER: "e9a5c5cb17f736fafd4c2ec1da3b3d331d6edbe8a0d32395855aeb2cdfd64b9f",
}

POSE_TASK = "pose_landmarker_full.task"
LICENSE_FILE = "LICENSE"
EXPECTED_OUTPUTS = {
    POSE_TASK: "ec488eee390e56e990b2ca3585e6f431e935fc77c74036133fe308ee50b1e4a1",
    LICENSE_FILE: "8707eef0533987efc5b155d64761eeb6e20793f50b9bd1a68dad1cf4719d0ed8",
}

ZIP_DATE = (1980, 1, 1, 0, 0, 0)
ALIGNMENT = 4


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _installed(dist: importlib.metadata.Distribution, name: str | os.PathLike[str]) -> pathlib.Path:
    """A file of an installed distribution: a wheel's files are plain files under site-packages."""
    return pathlib.Path(str(dist.locate_file(name)))


def read_sources() -> dict[str, bytes]:
    """The model files and the licence of the installed mediapipe 0.10.21, sha256-checked."""
    try:
        dist = importlib.metadata.distribution("mediapipe")
    except importlib.metadata.PackageNotFoundError:
        dist = None
    if dist is None or dist.version != VERSION:
        found = "no mediapipe" if dist is None else f"mediapipe {dist.version}"
        raise SystemExit(
            f"error: {sys.executable} has {found}; run this tool in a venv with "
            f"{REQUIREMENT} (--venv DIR makes one)"
        )
    sources = {name: _installed(dist, name).read_bytes() for name in SOURCE_SHA256}
    for name, expected in SOURCE_SHA256.items():
        if sha256(sources[name]) != expected:
            raise SystemExit(
                f"error: {name} has sha256 {sha256(sources[name])}, expected {expected}"
            )
    # dist.files is None without a RECORD: then no LICENSE either.
    licence = [f for f in dist.files or [] if f.name == "LICENSE" and ".dist-info" in str(f)]
    if len(licence) != 1:
        raise SystemExit(f"error: mediapipe {VERSION}'s dist-info has no single LICENSE file")
    sources[LICENSE_FILE] = _installed(dist, licence[0]).read_bytes()
    if b"Apache License\n                           Version 2.0" not in sources[LICENSE_FILE]:
        raise SystemExit(f"error: {licence[0]} is not the Apache License 2.0")
    return sources


def with_image_metadata(model: bytes, name: str, mean: float, std: float) -> bytes:
    """`model` with the input-normalisation metadata the mediapipe Tasks API reads."""
    from mediapipe.tasks.python.metadata.metadata_writers import metadata_writer

    writer = metadata_writer.MetadataWriter.create(bytearray(model))
    # Apache-2.0 asks modified files to say so: the description does.
    description = (
        f"BlazePose from {REQUIREMENT}'s wheel, weights unchanged; input metadata "
        "added by hafmat_jax's tools/build_person_models.py"
    )
    writer.add_general_info(name, description)
    writer.add_image_input(norm_mean=[mean], norm_std=[std])
    tflite, _ = writer.populate()
    return bytes(tflite)


def tensor_digests(model: bytes) -> dict[str, str | None]:
    """sha256 of every tensor's constant data (None for activations), by tensor name."""
    from mediapipe.tasks.metadata import schema_py_generated as schema

    root = schema.Model.GetRootAsModel(bytearray(model), 0)
    graph = root.Subgraphs(0)
    digests = {}
    for i in range(graph.TensorsLength()):
        tensor = graph.Tensors(i)
        buffer = root.Buffers(tensor.Buffer())
        data = buffer.DataAsNumpy().tobytes() if buffer.DataLength() else None
        digests[tensor.Name().decode()] = None if data is None else sha256(data)
    return digests


def write_bundle(path: pathlib.Path, members: dict[str, bytes]) -> None:
    """A stored (uncompressed) zip, each member aligned to 4 bytes, fixed timestamps.

    The layout of mediapipe's `model_asset_bundle_utils.create_model_asset_bundle`, with the
    timestamps fixed so the bundle is byte-reproducible.
    """
    from mediapipe.tasks.python.metadata.metadata_writers import model_asset_bundle_utils

    with model_asset_bundle_utils.AlignZipFile(path, mode="w", alignment=ALIGNMENT) as zf:
        for name, data in members.items():
            info = zipfile.ZipInfo(name, date_time=ZIP_DATE)
            info.compress_type = zipfile.ZIP_STORED
            info.external_attr = 0o644 << 16
            zf.writestr(info, data)


def build(out: pathlib.Path) -> dict[str, str]:
    """Write the two files of `assets/models/` to `out`; returns {file: sha256}."""
    sources = read_sources()
    detector = with_image_metadata(sources[DETECTOR], "pose_detector", 127.5, 127.5)
    landmarker = with_image_metadata(sources[LANDMARKER], "pose_landmarks_detector", 0.0, 255.0)
    for name, model in ((DETECTOR, detector), (LANDMARKER, landmarker)):
        if tensor_digests(model) != tensor_digests(sources[name]):
            raise SystemExit(f"error: adding metadata to {name} changed its tensors")
    out.mkdir(parents=True, exist_ok=True)
    write_bundle(
        out / POSE_TASK,
        {"pose_detector.tflite": detector, "pose_landmarks_detector.tflite": landmarker},
    )
    (out / LICENSE_FILE).write_bytes(sources[LICENSE_FILE])
    written = {}
    print(f"built from the installed {REQUIREMENT}:")
    for name in (POSE_TASK, LICENSE_FILE):
        data = (out / name).read_bytes()
        written[name] = sha256(data)
        expected = EXPECTED_OUTPUTS.get(name)
        if expected is None:
            match = ""
        elif expected == written[name]:
            match = " (as vendored)"
        else:
            match = " (DIFFERS from the vendored file)"
        print(f"  {out / name}: {len(data)} bytes, sha256 {written[name]}{match}")
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("assets/models"))
    parser.add_argument(
        "--venv",
        type=pathlib.Path,
        help=f"make this venv (python3.11, {REQUIREMENT}) if it is missing and run the tool in it",
    )
    args = parser.parse_args(argv)
    if args.venv is not None:
        python = args.venv / "bin" / "python"
        if not python.exists():
            subprocess.run(["python3.11", "-m", "venv", str(args.venv)], check=True)
            subprocess.run([str(python), "-m", "pip", "install", REQUIREMENT], check=True)
        command = [str(python), __file__, "--out", str(args.out)]
        return subprocess.run(command, check=False).returncode
    build(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
