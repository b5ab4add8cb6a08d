"""The dataset reader (train/data/reader.py) on tiny datasets written by tests/datasets.py."""

import json
import re
import shutil
import struct
import threading
import zlib

import numpy as np
import pytest
from datasets import GUIDANCE, KNOWN_AT, KNOWN_PIXEL, write_dataset, write_map

from hafmat_jax import guidance, io, schema
from hafmat_jax.errors import InputError
from train import data
from train.data.prefetch import Prefetcher

ALL_COMPONENTS = tuple(guidance.COMPONENTS)
TRAIN_VIEWS = 6  # 3 subjects x 2 views in the default write_dataset


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A valid 8-bit dataset, 16 x 16, and the values written into it."""
    root = tmp_path_factory.mktemp("base") / "ds"
    written = write_dataset(root)
    return root, written


@pytest.fixture
def broken(base, tmp_path):
    """A fresh copy of the base dataset to break."""
    root = tmp_path / "ds"
    shutil.copytree(base[0], root)
    return root


def _load_all(dataset):
    return {sample["path"]: sample for sample in map(dataset.load, range(len(dataset)))}


# --------------------------------------------------------------------------------------------------
# Values


def _check_values(dataset, written, root):
    loaded = _load_all(dataset)
    assert len(loaded) == TRAIN_VIEWS
    for path, sample in loaded.items():
        expected = written[path.replace(str(dataset.root), str(root))]
        keys = set(sample) - {"path"}
        assert keys == set(expected) if dataset.with_relit else keys <= set(expected)
        for name in keys:
            value = sample[name]
            assert value.dtype == np.float32, name
            np.testing.assert_allclose(value, expected[name], atol=1e-6, err_msg=name)
            if name != "mask":  # the pixel every map shares, written as a literal
                channels = value.shape[-1]
                np.testing.assert_allclose(value[KNOWN_AT], KNOWN_PIXEL[:channels], atol=1e-6)
        mask = sample["mask"]
        assert mask.shape == (16, 16, 1)
        assert mask[8, 8, 0] == 1.0 and mask[0, 0, 0] == 0.0
        assert set(np.unique(mask)) <= {0.0, 1.0}


def test_load_values_8bit(base):
    root, written = base
    dataset = data.Dataset(root, components=ALL_COMPONENTS, with_relit=True)
    assert dataset.resolution == 16 and len(dataset) == TRAIN_VIEWS
    _check_values(dataset, written, root)
    sample = dataset.load(0)
    assert sample["image"].shape == (16, 16, 3) and sample["roughness"].shape == (16, 16, 1)
    assert sample["pnor"].shape == (16, 16, 3) and sample["hm_sss"].shape == (16, 16, 1)
    assert sample["relit_real_3"].shape == (16, 16, 3)


@pytest.mark.parametrize(
    "bits, exr_maps",
    [(16, ()), (8, ("image", "mask", "normal", "roughness", "pnor", "hm_sss", "relit_syn"))],
    ids=["png16", "exr-mixed"],
)
def test_load_values_16bit_and_exr(tmp_path, bits, exr_maps):
    root = tmp_path / "ds"
    written = write_dataset(root, bits=bits, exr_maps=exr_maps)
    dataset = data.Dataset(root, components=ALL_COMPONENTS, with_relit=True)
    formats = {
        io.read_header(path).format for _, files in dataset.samples for path in files.values()
    }
    assert formats == ({"png8", "exr"} if exr_maps else {"png16"})
    _check_values(dataset, written, root)


def test_read_header(base, tmp_path):
    root, _ = base
    view = root / "train" / "s0" / "v0"
    assert io.read_header(view / "normal.png") == io.ImageHeader(16, 16, 3, "png8")
    assert io.read_header(view / "mask.png") == io.ImageHeader(16, 16, 1, "png8")
    assert io.read_header(root / "envmaps" / "syn.exr") == io.ImageHeader(4, 8, 3, "exr")
    io.write_png(tmp_path / "wide16.png", np.zeros((3, 5, 3)), bits=16)
    assert io.read_header(tmp_path / "wide16.png") == io.ImageHeader(3, 5, 3, "png16")


def test_envmap_and_meta(base):
    root, _ = base
    dataset = data.Dataset(root, split="test")
    assert len(dataset) == 2
    env = dataset.envmap("real_2")
    assert env.shape == (4, 8, 3) and env.dtype == np.float32 and env.min() >= 0
    assert dataset.meta["envmaps"]["real_2"]["seed"] == 1


# --------------------------------------------------------------------------------------------------
# Validation errors: each names the file and the problem in one line


def _edit_meta(root, edit):
    meta = json.loads((root / "meta.json").read_text())
    edit(meta)
    (root / "meta.json").write_text(json.dumps(meta))


def _truncate(path):
    content = path.read_bytes()
    path.write_bytes(content[: len(content) // 2])


def _palette_png(path):
    """A valid 8-bit palette PNG (colour type 3) written byte by byte."""

    def chunk(kind, payload):
        body = kind + payload
        return struct.pack(">I", len(payload)) + body + struct.pack(">I", zlib.crc32(body))

    rows = b"".join(b"\x00" + bytes(16) for _ in range(16))
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", 16, 16, 8, 3, 0, 0, 0))
        + chunk(b"PLTE", bytes(3))
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )


VIEW = "train/s1/v0"
BREAKAGES = {
    "missing map": (lambda r: (r / VIEW / "normal.png").unlink(), f"{VIEW}/normal.png", "missing"),
    "wrong size": (
        lambda r: io.write_png(r / VIEW / "diffuse.png", np.zeros((16, 8, 3))),
        f"{VIEW}/diffuse.png",
        "size 16 x 8, expected 16 x 16",
    ),
    "4-channel normal": (
        lambda r: io.write_png(r / VIEW / "normal.png", np.ones((16, 16, 4))),
        f"{VIEW}/normal.png",
        "4 channels, expected 3",
    ),
    "3-channel mask": (
        lambda r: io.write_png(r / VIEW / "mask.png", np.ones((16, 16, 3))),
        f"{VIEW}/mask.png",
        "3 channels, expected 1",
    ),
    "truncated PNG": (
        lambda r: _truncate(r / VIEW / "roughness.png"),
        f"{VIEW}/roughness.png",
        "truncated PNG",
    ),
    "not a PNG": (
        lambda r: (r / VIEW / "sss.png").write_bytes(b"GIF89a" + bytes(64)),
        f"{VIEW}/sss.png",
        "not a PNG",
    ),
    "palette PNG": (
        lambda r: _palette_png(r / VIEW / "specular.png"),
        f"{VIEW}/specular.png",
        "palette",
    ),
    "truncated EXR": (
        lambda r: (
            (r / VIEW / "image.png").unlink(),
            io.write_exr(r / VIEW / "image.exr", np.zeros((16, 16, 3))),
            _truncate(r / VIEW / "image.exr"),
        ),
        f"{VIEW}/image.exr",
        "not a readable EXR",
    ),
    "missing relit": (
        lambda r: (r / VIEW / "relit_real_4.png").unlink(),
        f"{VIEW}/relit_real_4.png",
        "missing",
    ),
    "meta not JSON": (
        lambda r: (r / "meta.json").write_text("{'format': 1"),
        "meta.json",
        "not valid JSON",
    ),
    "meta missing": (lambda r: (r / "meta.json").unlink(), "meta.json", "not found"),
    "wrong format string": (
        lambda r: _edit_meta(r, lambda m: m.update(format="hafmat-dataset/0")),
        "meta.json",
        "format is 'hafmat-dataset/0', expected 'hafmat-dataset/1'",
    ),
    "resolution not int": (
        lambda r: _edit_meta(r, lambda m: m.update(resolution="16")),
        "meta.json",
        "resolution must be a positive integer",
    ),
    "envmaps missing": (
        lambda r: _edit_meta(r, lambda m: m.pop("envmaps")),
        "meta.json",
        "envmaps is missing",
    ),
    "envmap name missing": (
        lambda r: _edit_meta(r, lambda m: m["envmaps"].pop("syn")),
        "meta.json",
        "envmaps is missing syn",
    ),
    "envmap file missing": (
        lambda r: (r / "envmaps" / "real_3.exr").unlink(),
        "envmaps/real_3.exr",
        "envmap file not found",
    ),
    "envmap not H x 2H": (
        lambda r: io.write_exr(r / "envmaps" / "real_1.exr", np.ones((4, 4, 3))),
        "envmaps/real_1.exr",
        "H x 2H x 3",
    ),
    "envmap samples": (
        lambda r: _edit_meta(r, lambda m: m["envmaps"]["real_2"].update(samples=0)),
        "meta.json",
        "envmaps.real_2.samples must be an integer > 0",
    ),
    "splits missing": (
        lambda r: _edit_meta(r, lambda m: m.pop("splits")),
        "meta.json",
        "splits is missing",
    ),
    "split subject missing": (
        lambda r: shutil.rmtree(r / "train" / "s2"),
        "train/s2",
        "missing, but listed in",
    ),
    "point light": (
        lambda r: _edit_meta(r, lambda m: m["point_light"].update(position=[1, 2])),
        "meta.json",
        "point_light.position must be a list of 3 numbers",
    ),
}


@pytest.mark.parametrize("breakage", list(BREAKAGES))
def test_validation_errors_name_the_path(broken, breakage):
    breakage, path, problem = BREAKAGES[breakage]
    breakage(broken)
    with pytest.raises(InputError) as error:
        data.Dataset(broken, with_relit=True)
    message = str(error.value)
    assert "\n" not in message
    assert str(broken / path) in message
    assert problem in message


LOAD_BREAKAGES = {
    "EXR out of range": ("roughness", np.full((16, 16, 1), 1.5), "values span"),
    "EXR NaN": ("normal", np.full((16, 16, 3), np.nan), "NaN"),
    "grey mask": ("mask", np.full((16, 16, 1), 0.5), "not a binary mask"),
}


def _corrupt_pixels(path):
    """Flip bytes inside the IDAT data: the header and the IEND tail stay intact."""
    content = bytearray(path.read_bytes())
    start = content.index(b"IDAT") + 6
    content[start : start + 8] = bytes(255 - b for b in content[start : start + 8])
    path.write_bytes(bytes(content))


@pytest.mark.parametrize("breakage", [*LOAD_BREAKAGES, "corrupt PNG data"])
def test_load_errors_name_the_path(broken, breakage):
    view = broken / VIEW
    if breakage == "corrupt PNG data":
        path, problem = view / "diffuse.png", ""
        _corrupt_pixels(path)
    else:
        name, values, problem = LOAD_BREAKAGES[breakage]
        (view / f"{name}.png").unlink()
        path = view / f"{name}.exr"
        if breakage == "EXR NaN":
            io.write_exr(path, np.zeros((16, 16, 3)))  # io refuses to write NaN: poke it in
            _write_exr_unchecked(path, values)
        else:
            io.write_exr(path, values)
    dataset = data.Dataset(broken)  # headers are fine: the problem shows on load
    index = [p for p, _ in dataset.samples].index(str(view))
    with pytest.raises(InputError) as error:
        dataset.load(index)
    message = str(error.value)
    assert str(path) in message and problem in message and "\n" not in message


def _write_exr_unchecked(path, values):
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": values.astype(np.float32)}) as exr:
        exr.write(str(path))


def test_bad_arguments(base):
    root, _ = base
    with pytest.raises(InputError, match="split 'val' is not in"):
        data.Dataset(root, split="val")
    with pytest.raises(InputError, match="components: unknown guidance component 'pnorm'"):
        data.Dataset(root, components=("pnorm",))
    dataset = data.Dataset(root)
    with pytest.raises(InputError, match="batch_size"):
        dataset.batches(0, seed=0)
    with pytest.raises(InputError, match="shard"):
        dataset.batches(1, seed=0, shard=(2, 2))
    with pytest.raises(InputError, match="start must be in"):
        dataset.batches(2, seed=0, start=4)
    with pytest.raises(InputError, match="more than the 6 samples"):
        data.iterate(dataset, 4, seed=0, shard=(0, 2))


# --------------------------------------------------------------------------------------------------
# skip_bad, empty split, components


def test_skip_bad_skips_and_logs_once(broken, capsys):
    (broken / VIEW / "normal.png").unlink()
    dataset = data.Dataset(broken, skip_bad=True)
    assert len(dataset) == TRAIN_VIEWS - 1
    assert str(broken / VIEW) not in [p for p, _ in dataset.samples]
    skipped = [line for line in capsys.readouterr().err.splitlines() if str(broken / VIEW) in line]
    assert len(skipped) == 1 and "normal.png" in skipped[0] and skipped[0].startswith("warning: ")


def test_skip_bad_at_load_time(broken, capsys):
    """A sample that only fails to decode is replaced by the next one, and reported once."""
    _corrupt_pixels(broken / VIEW / "diffuse.png")
    strict = data.Dataset(broken)
    with pytest.raises(InputError, match=r"diffuse\.png"):
        for _ in strict.batches(1, seed=0, prefetch=0):
            pass
    with data.Dataset(broken, skip_bad=True) as dataset:
        paths = [p for p, _ in dataset.samples]
        bad = paths.index(str(broken / VIEW))
        for epoch in range(2):
            order = dataset.epoch_order(0, epoch)
            seen = [b["path"][0] for b in dataset.batches(1, seed=0, epoch=epoch, prefetch=2)]
            expected = [paths[i if i != bad else (bad + 1) % len(paths)] for i in order]
            assert seen == expected
    logged = [line for line in capsys.readouterr().err.splitlines() if "diffuse.png" in line]
    assert len(logged) == 1


def test_empty_split(broken):
    for subject in ("t0",):
        shutil.rmtree(broken / "test" / subject)
    _edit_meta(broken, lambda m: m["splits"].update(test=[]))
    with pytest.raises(InputError, match=re.escape(f"no samples in {broken / 'test'}") + "$"):
        data.Dataset(broken, split="test")
    shutil.rmtree(broken / "test")
    with pytest.raises(InputError, match=re.escape(f"no samples in {broken / 'test'}")):
        data.Dataset(broken, split="test")


def test_components_select_what_is_loaded(broken):
    materials = {"image", "mask", "normal", "diffuse", "roughness", "specular", "sss", "path"}
    assert set(data.Dataset(broken).load(0)) == materials
    assert set(data.Dataset(broken, components=("image",)).load(0)) == materials
    chosen = ("pnor", "hm_specular", "afhr_diffuse")
    assert set(data.Dataset(broken, components=chosen).load(0)) == materials | set(chosen)
    with_relit = data.Dataset(broken, with_relit=True).load(0)
    assert {k for k in with_relit if k.startswith("relit_")} == {
        schema.relit_name(n) for n in schema.RELIT_NAMES
    }

    # A missing guidance map matters only to a dataset that uses it.
    (broken / VIEW / "guidance" / "hm_sss.png").unlink()
    others = tuple(name for name in GUIDANCE if name != "hm_sss")
    assert len(data.Dataset(broken, components=others)) == TRAIN_VIEWS
    with pytest.raises(
        InputError, match=re.escape(f"{broken / VIEW}/guidance/hm_sss.png: missing")
    ):
        data.Dataset(broken, components=("pnor", "hm_sss"))


# --------------------------------------------------------------------------------------------------
# Batching: shuffling, resume, sharding, prefetch


def _paths(batches):
    return [list(b["path"]) for b in batches]


def test_shuffling_is_deterministic_and_covers_each_epoch(base):
    root, _ = base
    first, second = data.Dataset(root), data.Dataset(root)
    everyone = sorted(p for p, _ in first.samples)
    orders = []
    for epoch in range(4):
        a = _paths(first.batches(2, seed=5, epoch=epoch))
        b = _paths(second.batches(2, seed=5, epoch=epoch, prefetch=0))
        assert a == b
        assert len(a) == first.epoch_batches(2) == 3
        flat = [p for batch in a for p in batch]
        assert sorted(flat) == everyone  # each sample exactly once per epoch
        orders.append(flat)
    assert len({tuple(o) for o in orders}) > 1  # epochs are shuffled differently
    other_seeds = {
        tuple(p for b in _paths(first.batches(2, seed=seed, epoch=0)) for p in b)
        for seed in range(6, 10)
    }
    assert other_seeds - {tuple(orders[0])}  # so are seeds


def test_batch_arrays(base):
    root, _ = base
    dataset = data.Dataset(root, components=("pnor",))
    batch = next(iter(dataset.batches(4, seed=1)))
    assert batch["image"].shape == (4, 16, 16, 3) and batch["mask"].shape == (4, 16, 16, 1)
    assert batch["pnor"].dtype == np.float32 and batch["valid"].tolist() == [True] * 4
    for k, path in enumerate(batch["path"]):
        index = [p for p, _ in dataset.samples].index(path)
        np.testing.assert_array_equal(batch["normal"][k], dataset.load(index)["normal"])


def test_drop_last_false_pads_and_marks(base):
    root, _ = base
    dataset = data.Dataset(root)
    assert dataset.epoch_batches(4) == 1 and dataset.epoch_batches(4, drop_last=False) == 2
    batches = list(dataset.batches(4, seed=0, drop_last=False))
    assert [b["valid"].tolist() for b in batches] == [[True] * 4, [True, True, False, False]]
    real = [p for b in batches for p, ok in zip(b["path"], b["valid"]) if ok]
    assert sorted(real) == sorted(p for p, _ in dataset.samples)


def test_resume_yields_exactly_the_remaining_batches(base):
    root, _ = base
    dataset = data.Dataset(root)
    full = list(data.iterate(dataset, 2, seed=3, end_epoch=3))
    assert [(e, p) for e, p, _ in full] == [(e, p) for e in range(3) for p in range(3)]
    for k in (0, 2, 4, 8):
        epoch, position, _ = full[k]
        resumed = list(
            data.iterate(dataset, 2, 3, start_epoch=epoch, start_position=position + 1, end_epoch=3)
        )
        assert [(e, p, list(b["path"])) for e, p, b in resumed] == [
            (e, p, list(b["path"])) for e, p, b in full[k + 1 :]
        ]
        for (_, _, got), (_, _, want) in zip(resumed, full[k + 1 :]):
            np.testing.assert_array_equal(got["diffuse"], want["diffuse"])
    # Dataset.batches with start= agrees with iterate.
    assert _paths(dataset.batches(2, seed=3, epoch=1, start=1)) == [
        list(b["path"]) for e, p, b in full if e == 1 and p >= 1
    ]


@pytest.mark.parametrize("drop_last", [True, False])
def test_sharding_two_processes(base, drop_last):
    root, _ = base
    dataset = data.Dataset(root)
    shards = [
        list(dataset.batches(2, seed=9, epoch=1, shard=(i, 2), drop_last=drop_last))
        for i in range(2)
    ]
    whole = list(dataset.batches(4, seed=9, epoch=1, shard=(0, 1), drop_last=drop_last))
    count = dataset.epoch_batches(2, shard=(0, 2), drop_last=drop_last)
    assert len(shards[0]) == len(shards[1]) == len(whole) == count == (1 if drop_last else 2)
    seen = []
    for position, global_batch in enumerate(whole):
        parts = [shards[i][position] for i in range(2)]
        # Process 0 takes the first half of each global batch, process 1 the second.
        assert [p for part in parts for p in part["path"]] == list(global_batch["path"])
        assert [v for part in parts for v in part["valid"]] == list(global_batch["valid"])
        seen += [p for part in parts for p, ok in zip(part["path"], part["valid"]) if ok]
    assert len(seen) == len(set(seen))  # no overlap
    assert len(seen) == (4 if drop_last else TRAIN_VIEWS)


def test_prefetch_matches_no_prefetch(base):
    root, _ = base
    with data.Dataset(root, components=ALL_COMPONENTS, workers=3) as dataset:
        plain = list(dataset.batches(2, seed=2, epoch=1, prefetch=0))
        for prefetch in (1, 4):
            ahead = list(dataset.batches(2, seed=2, epoch=1, prefetch=prefetch))
            assert len(ahead) == len(plain)
            for a, b in zip(ahead, plain):
                assert a.keys() == b.keys()
                for name in a:
                    np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_prefetcher_keeps_order_and_raises_at_the_failing_batch():
    """Items finish out of order (later ones first) but batches come back in plan order."""
    import time

    def load(item):
        time.sleep(0.002 * (5 - item % 5))
        if item == 13:
            raise InputError("item 13 is bad")
        return item * 10

    jobs = [list(range(k, k + 3)) for k in range(0, 12, 3)]
    prefetcher = Prefetcher(workers=3)
    for depth in (0, 1, 3):
        got = list(prefetcher.stream(jobs, list, load, lambda job, items: items, depth))
        assert got == [(job, [10 * i for i in job]) for job in jobs]
    stream = prefetcher.stream([[0, 1], [12, 13], [2]], list, load, lambda j, x: x, 2)
    assert next(stream) == ([0, 1], [0, 10])
    with pytest.raises(InputError, match="item 13"):
        next(stream)
    prefetcher.close()
    with pytest.raises(RuntimeError, match="closed"):
        next(prefetcher.stream(jobs, list, load, lambda j, x: x, 1))


def _data_threads():
    return [t for t in threading.enumerate() if t.name.startswith("hafmat-data")]


def test_close_stops_prefetch_threads(base):
    root, _ = base
    before = len(_data_threads())
    with data.Dataset(root, workers=2) as dataset:
        stream = data.iterate(dataset, 1, seed=0, prefetch=3)
        next(stream)  # leave it mid-way: its pending loads are cancelled on close
        assert len(_data_threads()) > before
    assert len(_data_threads()) == before
    with pytest.raises(RuntimeError, match="closed"):
        next(iter(dataset.batches(1, seed=0)))
    assert set(dataset.load(0)) >= {"image", "mask"}  # direct loading still works


def test_written_values_survive_a_round_trip(tmp_path):
    """The helper's own promise (exact grid values) holds for each format, so the tests above
    compare against what was really written."""
    values = np.linspace(0, 1, 48).reshape(4, 4, 3)
    for bits, suffix in ((8, ".png"), (16, ".png"), (None, ".exr")):
        path = tmp_path / f"m{bits}{suffix}"
        stored = write_map(path, values, bits)
        decoded = io.read_exr(path) if bits is None else io.read_image(path)
        np.testing.assert_allclose(decoded, stored, atol=1e-7)
        np.testing.assert_allclose(stored, values, atol=0.5 / (2 ** (bits or 24) - 1) + 1e-7)


def test_antialiased_mask_is_binarised(broken):
    """A few soft edge pixels are fine (and thresholded at 0.5); the mask comes back in {0, 1}."""
    mask = np.zeros((16, 16, 1))
    mask[4:12, 4:12] = 1.0
    mask[4, 4:8, 0] = (0.3, 0.5, 0.7, 0.9)  # 4 / 256 soft pixels
    write_map(broken / VIEW / "mask.png", mask, 8)
    dataset = data.Dataset(broken)
    loaded = dataset.load([p for p, _ in dataset.samples].index(str(broken / VIEW)))["mask"]
    expected = mask.copy()
    expected[4, 4:8, 0] = (0.0, 1.0, 1.0, 1.0)
    np.testing.assert_array_equal(loaded, expected)


def test_validate_false_defers_problems_to_load(broken):
    io.write_png(broken / VIEW / "specular.png", np.zeros((8, 8, 1)))
    with pytest.raises(InputError, match="size 8 x 8"):
        data.Dataset(broken)
    dataset = data.Dataset(broken, validate=False)
    assert len(dataset) == TRAIN_VIEWS
    index = [p for p, _ in dataset.samples].index(str(broken / VIEW))
    with pytest.raises(InputError, match=re.escape(f"{broken / VIEW}/specular.png: decoded shape")):
        dataset.load(index)


def test_unlisted_subject_is_ignored_with_a_warning(broken, capsys):
    shutil.copytree(broken / "train" / "s0", broken / "train" / "extra")
    dataset = data.Dataset(broken)
    assert len(dataset) == TRAIN_VIEWS
    assert "extra is not listed" in capsys.readouterr().err


def test_iterate_rolls_over_and_defaults_to_the_jax_process(base):
    root, _ = base
    dataset = data.Dataset(root)
    assert dataset.epoch_batches(2) == dataset.epoch_batches(2, shard=(0, 1))  # one process
    # A resume point at the end of an epoch starts the next one.
    epoch, position, batch = next(data.iterate(dataset, 2, 4, start_epoch=1, start_position=3))
    first_of_epoch_2 = next(iter(dataset.batches(2, seed=4, epoch=2)))
    assert (epoch, position) == (2, 0)
    assert list(batch["path"]) == list(first_of_epoch_2["path"])
