"""hafmat_jax.person: the person mask and keypoints of a photo, and the vendored model's build."""

import hashlib
import importlib.util
import pathlib
import subprocess
import sys
import warnings

import numpy as np
import pytest
from skimage import data
from skimage.draw import ellipse, polygon

from hafmat_jax import io, person
from hafmat_jax.errors import InputError

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _iou(a, b):
    return np.logical_and(a, b).sum() / np.logical_or(a, b).sum()


def _astronaut_region():
    """A hand-drawn outline of the astronaut (head ellipse + suit polygon, helmet excluded)."""
    region = np.zeros((512, 512), bool)
    rows, cols = ellipse(100, 228, 85, 75, shape=region.shape)
    region[rows, cols] = True
    suit_rows = [512, 300, 230, 185, 185, 250, 340, 380, 512]
    suit_cols = [20, 25, 45, 120, 310, 350, 360, 290, 280]
    rows, cols = polygon(suit_rows, suit_cols, shape=region.shape)
    region[rows, cols] = True
    return region


@pytest.fixture(scope="module")
def astronaut():
    image = data.astronaut()
    return image, person.find_person(image)


def test_astronaut_one_person_mask_and_keypoints(astronaut):
    _, found = astronaut
    assert found.count == 1
    assert found.mask.shape == (512, 512) and found.mask.dtype == np.float32
    assert found.keypoints.shape == (33, 2) and found.visibility.shape == (33,)
    assert found.world.shape == (33, 3) and len(person.KEYPOINT_NAMES) == 33
    assert 0.0 <= found.mask.min() and found.mask.max() <= 1.0
    mask = found.mask > 0.5
    assert _iou(mask, _astronaut_region()) > 0.8
    assert mask[100:150, 200:245].all()  # the face centre
    assert not mask[:64, :64].any() and not mask[:64, -64:].any()  # the top corners
    assert mask[40:260, 390:450].mean() < 0.01  # the space shuttle model
    assert mask[:200, :50].mean() < 0.01  # the flag

    nose, left, right = (
        person.KEYPOINT_NAMES.index(k) for k in ("nose", "left_shoulder", "right_shoulder")
    )
    (nose_x, nose_y), (left_x, left_y), (right_x, right_y) = found.keypoints[[nose, left, right]]
    assert 190 < nose_x < 260 and 90 < nose_y < 160  # on the face
    assert left_y > nose_y + 60 and right_y > nose_y + 60  # shoulders below it
    assert left_x > nose_x > right_x  # facing the camera: her left is the image's right
    assert found.visibility[[nose, left, right]].min() > 0.9
    # World keypoints: metres, y down, origin between the hips.
    assert 0.2 < np.linalg.norm(found.world[left] - found.world[right]) < 0.5
    assert found.world[nose, 1] < -0.3


def test_input_forms_give_the_same_person(astronaut):
    image, found = astronaut
    rgba = np.concatenate([image, np.full((512, 512, 1), 255, np.uint8)], axis=-1)
    for same in (image.astype(np.float32) / 255.0, rgba):
        again = person.find_person(same)
        np.testing.assert_allclose(again.keypoints, found.keypoints, atol=1e-3)
        np.testing.assert_allclose(again.mask, found.mask, atol=1e-4)
    grey = person.find_person(data.camera())  # [H, W] uint8: the cameraman
    assert grey.count == 1 and grey.mask.shape == (512, 512)


def test_the_models_load_once(astronaut):
    image, _ = astronaut
    before = person._landmarker.cache_info()
    person.find_person(image)
    after = person._landmarker.cache_info()
    assert after.misses == before.misses and after.currsize == 2


@pytest.mark.parametrize("kind", ["blank", "noise"])
def test_no_person_is_one_line(kind):
    rng = np.random.default_rng(0)
    image = np.zeros((256, 256, 3), np.uint8) if kind == "blank" else rng.random((256, 256, 3))
    with pytest.raises(InputError, match=f"^{kind}.png: no person found") as caught:
        person.find_person(image, name=f"{kind}.png")
    assert "\n" not in str(caught.value)


def test_two_people(astronaut):
    image, _ = astronaut
    pair = np.concatenate([image, image], axis=1)
    with pytest.raises(InputError, match=r"^pair: 2 people found .*allow_several=True") as caught:
        person.find_person(pair, name="pair")
    assert "\n" not in str(caught.value)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        kept = person.find_person(pair, name="pair", allow_several=True)
    assert kept.count == 2
    assert [str(w.message) for w in seen if "2 people found" in str(w.message)]
    mask = kept.mask > 0.5  # one astronaut's mask, not both
    assert mask[:, :512].any() != mask[:, 512:].any()


@pytest.mark.parametrize(
    "crop", [(slice(40, 190), slice(150, 300)), (slice(20, 300), slice(60, 360))]
)
def test_a_close_up_has_too_little_body(astronaut, crop):
    image, _ = astronaut
    with pytest.raises(InputError, match=r"^crop: too little body in view") as caught:
        person.find_person(image[crop], name="crop")
    assert "\n" not in str(caught.value)
    found = person.find_person(image[crop], name="crop", min_body_keypoints=0)
    assert found.count == 1


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.zeros((8, 8, 5), np.uint8), "expected an"),
        (np.zeros((2, 8, 8, 3), np.uint8), "expected an"),
        (np.zeros((0, 8, 3), np.uint8), "is empty"),
        (np.full((8, 8, 3), 2.0), r"must lie in \[0, 1\]"),
        (np.full((8, 8, 3), np.nan), "NaN"),
        (np.zeros((8, 8, 3), np.int32), "uint8 or float"),
        ("photo.jpg", "expected an"),
    ],
)
def test_bad_arrays_are_one_line(image, message):
    with pytest.raises(InputError, match=f"^photo: .*{message}"):
        person.find_person(image, name="photo")


def test_missing_mediapipe_or_model_is_one_line(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "mediapipe", None)
    with pytest.raises(InputError, match=r"needs mediapipe .*pip install -e '\.\[photo\]'"):
        person._mediapipe()
    monkeypatch.undo()
    monkeypatch.setattr(person, "POSE_MODEL", tmp_path / "gone.task")
    with pytest.raises(
        InputError, match=r"gone\.task is missing: run tools/build_person_models\.py"
    ):
        person._landmarker.__wrapped__(person.DETECTION_CONFIDENCE)


def test_synthetic_views_masks(synth_dataset):
    """Every view of the session's synthetic dataset (128², 6 views): one person, its mask."""
    views = sorted(synth_dataset.glob("*/subject_*/view_*"))
    assert len(views) == 6
    for view in views:
        found = person.find_person(io.read_image(view / "image.png"), name=str(view))
        truth = io.read_mask(view / "mask.png")[..., 0] > 0.5
        assert found.count == 1
        assert _iou(found.mask > 0.5, truth) > 0.9, view


def test_quiet_process():
    """A process that finds a person writes nothing to stderr (mediapipe's native log held back)."""
    code = (
        "from skimage import data; from hafmat_jax import person; "
        "print(person.find_person(data.astronaut()).count)"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout == "1\n" and done.stderr == ""


def _build_tool():
    path = ROOT / "tools" / "build_person_models.py"
    spec = importlib.util.spec_from_file_location("build_person_models", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_vendored_files_are_the_built_ones():
    tool = _build_tool()
    models = ROOT / "assets" / "models"
    assert person.POSE_MODEL == models / tool.POSE_TASK
    for name, digest in tool.EXPECTED_OUTPUTS.items():
        assert hashlib.sha256((models / name).read_bytes()).hexdigest() == digest, name
    total = sum(f.stat().st_size for f in models.iterdir())
    assert total < 20 * 2**20


def test_build_tool_refuses_another_mediapipe():
    with pytest.raises(
        SystemExit, match=r"has mediapipe 1\..*run this tool in a venv with mediapipe==0\.10\.21"
    ):
        _build_tool().read_sources()
