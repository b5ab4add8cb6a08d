"""Find the person in a photo: segmentation mask, 33 2D keypoints and 33 metric 3D keypoints.

`find_person(image)` runs mediapipe's BlazePose pose landmarker (the "full" model, vendored in
`assets/models/`, built by `tools/build_person_models.py`; docs/person.md) on the CPU, offline. It
needs the `[photo]` extra (`mediapipe`, which `[test]` includes). NumPy in, NumPy out:

    person = find_person(io.read_image("photo.jpg"))
    person.mask        # [H, W] float32 in [0, 1]: this person's segmentation, at the photo's size
    person.keypoints   # [33, 2] float32 pixel coordinates (x, y), in `KEYPOINT_NAMES` order
    person.visibility  # [33] float32 in [0, 1]: how likely each keypoint is in view (not occluded)
    person.world       # [33, 3] float32 metres, mediapipe's world landmarks (axes below)
    person.count       # int: how many people the photo holds (1, or 2 with allow_several=True)

A photo that cannot give one usable person raises `hafmat_jax.errors.InputError` with one line
naming the image and the problem (never a mask of the wrong thing):

- no person found (the detector keys on a face: a body without its head is not found);
- two people, unless `allow_several=True`, which keeps the larger one and says so with
  `warnings.warn` (the only warning this module gives);
- a crop with too little body: fewer than `min_body_keypoints` (default `MIN_BODY_KEYPOINTS`)
  of the 22 keypoints from the shoulders down visible inside the frame (a face or head close-up);
- an image that is not [H, W], [H, W, 1-4] uint8 or float in [0, 1].

Two people: the landmarker looks for up to two, first with mediapipe's default detection
confidence (`DETECTION_CONFIDENCE`, which gives the person returned), then, to find a second
person the default misses (it does miss one of two identical astronauts side by side), with
`SECOND_PERSON_CONFIDENCE`. Two detections whose masks overlap (IoU > `SAME_PERSON_IOU`) are one
person (the lower threshold can find the same person twice).

Cost: the first call imports mediapipe (about 0.8 s) and loads the two landmarkers (0.2 s), once
per process (cached); then a 512 x 512 photo takes about 40 ms a pass, 80-120 ms for the usual
two (2-core Intel Xeon under load; docs/person.md "Measurements").
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import functools
import os
import pathlib
import re
import sys
import tempfile
import threading
import warnings
from typing import NamedTuple

import numpy as np

from hafmat_jax.errors import InputError

MODEL_DIR = pathlib.Path(__file__).resolve().parents[1] / "assets" / "models"
POSE_MODEL = MODEL_DIR / "pose_landmarker_full.task"
"""BlazePose detector + "full" landmarker as one mediapipe Tasks bundle (docs/person.md)."""

KEYPOINT_NAMES = (
    "nose",
    "left_eye_inner",
    "left_eye",
    "left_eye_outer",
    "right_eye_inner",
    "right_eye",
    "right_eye_outer",
    "left_ear",
    "right_ear",
    "mouth_left",
    "mouth_right",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_pinky",
    "right_pinky",
    "left_index",
    "right_index",
    "left_thumb",
    "right_thumb",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_heel",
    "right_heel",
    "left_foot_index",
    "right_foot_index",
)
"""BlazePose's 33 keypoints in output order; left and right are the person's own."""
FIRST_BODY_KEYPOINT = KEYPOINT_NAMES.index("left_shoulder")
"""Keypoints 0-10 are the face; 11-32 (shoulders down) are the body."""

DETECTION_CONFIDENCE = 0.5
"""mediapipe's default detector threshold: the person `find_person` returns passes it."""
SECOND_PERSON_CONFIDENCE = 0.4
"""The lower threshold of the pass that looks for a second person."""
MAX_PEOPLE = 2
"""How many people each pass of the landmarker looks for (`num_poses`)."""
SAME_PERSON_IOU = 0.5
"""Two detections whose masks (> 0.5) overlap more than this are one person."""
VISIBLE = 0.5
"""A keypoint with visibility above this, inside the frame, counts as visible."""
MIN_BODY_KEYPOINTS = 3
"""Visible body keypoints (of the 22 from the shoulders down) a photo needs by default."""


class Person(NamedTuple):
    """One person in a photo of H x W pixels (`find_person`).

    Attributes:
        mask: [H, W] float32 in [0, 1], the person's segmentation at the photo's resolution.
        keypoints: [33, 2] float32 pixel coordinates (x, y) of `KEYPOINT_NAMES`: mediapipe's
            normalised coordinates times W and H, so x runs over [0, W] from the photo's left
            edge to its right and y over [0, H] from the top. Keypoints out of view are
            extrapolated and may lie outside that range.
        visibility: [33] float32 in [0, 1], how likely each keypoint is visible (in the frame
            and not occluded).
        world: [33, 3] float32 metric 3D keypoints, mediapipe's world landmarks: metres, origin
            between the hips, x toward the photo's right, y down, z away from the camera (so
            the camera axes of docs/conventions.md#camera-and-pixels, y up and z toward the viewer,
            are (x, -y, -z)).
        count: how many people the photo holds (1; 2 only with `allow_several=True`).
    """

    mask: np.ndarray
    keypoints: np.ndarray
    visibility: np.ndarray
    world: np.ndarray
    # The public name (docs/person.md) shadows tuple.count(), which no caller of a Person uses.
    count: int  # type: ignore[assignment]


# -------------------------------------------------------------------------------------------------
# Input


def _as_rgb8(image, name):
    """`image` as a C-contiguous [H, W, 3] uint8 array (sRGB), or a one-line InputError."""
    try:
        array = np.asarray(image)
    except Exception as error:  # an object numpy cannot read as an array
        raise InputError(f"{name}: not an image array ({type(error).__name__})") from None
    if array.ndim == 3 and array.shape[-1] in (1, 2, 3, 4):
        channels = array.shape[-1]
    elif array.ndim == 2:
        array, channels = array[..., None], 1
    else:
        raise InputError(
            f"{name}: expected an [H, W] or [H, W, C] image with C in 1-4, got shape {array.shape}"
        )
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise InputError(f"{name}: the image is empty (shape {array.shape})")
    colour = array[..., :3] if channels >= 3 else np.repeat(array[..., :1], 3, axis=-1)
    if colour.dtype == np.uint8:
        rgb = colour
    elif colour.dtype.kind == "f":
        if not np.isfinite(colour).all():
            raise InputError(f"{name}: the image holds NaN or infinite values")
        low, high = float(colour.min()), float(colour.max())
        if low < 0.0 or high > 1.0:
            raise InputError(
                f"{name}: float pixels must lie in [0, 1], got [{low:.4g}, {high:.4g}]"
            )
        rgb = np.rint(colour * 255.0).astype(np.uint8)
    else:
        raise InputError(f"{name}: pixels must be uint8 or float in [0, 1], got {colour.dtype}")
    return np.ascontiguousarray(rgb)


# -------------------------------------------------------------------------------------------------
# The landmarkers (loaded once per process)

# mediapipe's C++ side prints its set-up and tear-down to stderr (LiteRT and XNNPACK INFO lines,
# a "Sparsity tensors" warning per sparse layer, a projection note on the first photo): these
# lines are dropped, anything else it prints is passed on.  Some go through C stdio's buffer,
# flushed (fflush(NULL)) before stderr is put back.
_NOISE = re.compile(
    rb"^(INFO: |WARNING: \[model_load\.cc|WARNING: Logging before InitGoogle|"
    rb"[IW]\d{4} [\d:. ]+\d+ landmark_projection_calculator\.cc)"
)
_LOCK = threading.Lock()


@functools.cache
def _libc():
    return ctypes.CDLL(None)


@contextlib.contextmanager
def _quiet_native_stderr():
    """Hold back what native code writes to file descriptor 2; pass on all but `_NOISE`."""
    fd = 2  # where native code writes, whatever sys.stderr is now
    if sys.stderr is not None:
        sys.stderr.flush()
    try:
        saved = os.dup(fd)
    except OSError:  # no stderr to redirect (closed): nothing to hold back
        yield
        return
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), fd)
        try:
            yield
        finally:
            _libc().fflush(None)
            os.dup2(saved, fd)
            os.close(saved)
            held.seek(0)
            kept = [line for line in held.read().splitlines(True) if not _NOISE.match(line)]
            if kept:
                os.write(fd, b"".join(kept))


def _mediapipe():
    """The mediapipe modules, or a one-line InputError saying how to install them."""
    try:
        import mediapipe
        from mediapipe.tasks.python import BaseOptions, vision
    except ImportError as error:
        message = f"find_person needs mediapipe ({error}): pip install -e '.[photo]'"
        raise InputError(message) from None
    return mediapipe, BaseOptions, vision


@functools.cache
def _landmarker(min_detection_confidence):
    """A mediapipe PoseLandmarker on `POSE_MODEL` (IMAGE mode, up to `MAX_PEOPLE`, masks on)."""
    _, base_options, vision = _mediapipe()
    if not POSE_MODEL.is_file():
        raise InputError(
            f"{POSE_MODEL} is missing: run tools/build_person_models.py (docs/person.md)"
        )
    options = vision.PoseLandmarkerOptions(
        base_options=base_options(model_asset_path=str(POSE_MODEL)),
        running_mode=vision.RunningMode.IMAGE,
        num_poses=MAX_PEOPLE,
        min_pose_detection_confidence=min_detection_confidence,
        output_segmentation_masks=True,
    )
    with _quiet_native_stderr():
        landmarker = vision.PoseLandmarker.create_from_options(options)
    # Closed before interpreter shutdown, where mediapipe's own __del__ would fail noisily.
    atexit.register(_close, landmarker)
    return landmarker


def _close(landmarker):
    with _quiet_native_stderr():
        landmarker.close()


def load_models():
    """Load (once per process) both landmarkers `find_person` uses; about 1 s with the import."""
    with _LOCK:
        for confidence in (DETECTION_CONFIDENCE, SECOND_PERSON_CONFIDENCE):
            _landmarker(confidence)


# -------------------------------------------------------------------------------------------------
# Detection


def _detect(rgb, min_detection_confidence):
    """Every pose one landmarker pass finds: a list of Person (count 1), larger masks first."""
    mediapipe, _, _ = _mediapipe()
    height, width = rgb.shape[:2]
    with _LOCK:
        landmarker = _landmarker(min_detection_confidence)
        with _quiet_native_stderr():
            result = landmarker.detect(
                mediapipe.Image(image_format=mediapipe.ImageFormat.SRGB, data=rgb)
            )
    poses = []
    masks = result.segmentation_masks or []
    for landmarks, world, mask in zip(result.pose_landmarks, result.pose_world_landmarks, masks):
        normalised = np.array([[p.x, p.y] for p in landmarks], np.float32)
        soft = np.asarray(mask.numpy_view(), np.float32).reshape(height, width)
        poses.append(
            Person(
                mask=np.clip(soft, 0.0, 1.0),
                keypoints=normalised * np.array([width, height], np.float32),
                visibility=np.array([p.visibility or 0.0 for p in landmarks], np.float32),
                world=np.array([[p.x, p.y, p.z] for p in world], np.float32),
                count=1,
            )
        )
    return sorted(poses, key=_area, reverse=True)


def _area(person):
    """Pixels of the person's mask above 0.5."""
    return int((person.mask > 0.5).sum())


def _same_person(a, b):
    """Whether two detections are one person: their masks overlap (IoU > SAME_PERSON_IOU)."""
    a, b = a.mask > 0.5, b.mask > 0.5
    union = np.logical_or(a, b).sum()
    return union > 0 and np.logical_and(a, b).sum() / union > SAME_PERSON_IOU


def _distinct(people):
    """`people` less any that is the same person as one before it."""
    kept = []
    for person in people:
        if not any(_same_person(person, other) for other in kept):
            kept.append(person)
    return kept


def visible_body_keypoints(person, height, width):
    """Indices of the body keypoints (shoulders down) visible inside an H x W frame."""
    x, y = person.keypoints[:, 0], person.keypoints[:, 1]
    visible = (person.visibility > VISIBLE) & (x >= 0) & (x <= width) & (y >= 0) & (y <= height)
    return [int(i) for i in np.flatnonzero(visible) if i >= FIRST_BODY_KEYPOINT]


def find_person(image, *, name="image", allow_several=False, min_body_keypoints=None):
    """The one person in a photo: mask, 2D and 3D keypoints (see `Person` and the module doc).

    Args:
        image: [H, W] or [H, W, C] (C = 1 grey, 2 grey + alpha, 3 RGB, 4 RGBA; alpha is ignored)
            sRGB photo, uint8 or float in [0, 1] (what `hafmat_jax.io.read_image` returns).
        name: what error and warning messages call the image (e.g. its file name).
        allow_several: with two people, keep the larger (by mask area) and warn, instead of
            raising InputError.
        min_body_keypoints: body keypoints (of the 22 from the shoulders down) that must be
            visible inside the frame; default `MIN_BODY_KEYPOINTS`.

    Returns:
        `Person`.

    Raises:
        InputError: one line naming `name`: a bad array, no person, two people (unless
            `allow_several`), too little body in view, or mediapipe not installed.
    """
    rgb = _as_rgb8(image, name)
    height, width = rgb.shape[:2]
    needed = MIN_BODY_KEYPOINTS if min_body_keypoints is None else int(min_body_keypoints)
    found = _distinct(_detect(rgb, DETECTION_CONFIDENCE))
    if not found:
        raise InputError(
            f"{name}: no person found (the pose detector looks for a person with the face in view)"
        )
    if len(found) < MAX_PEOPLE:
        found = _distinct(found + _detect(rgb, SECOND_PERSON_CONFIDENCE))
        found.sort(key=_area, reverse=True)
    person = found[0]
    if len(found) > 1:
        centres = ", ".join(f"x = {p.keypoints[0, 0]:.0f}" for p in found)
        message = f"{name}: {len(found)} people found (noses at {centres} px)"
        if not allow_several:
            raise InputError(
                f"{message}; crop the photo to one person, or pass "
                "allow_several=True to keep the larger"
            )
        warnings.warn(
            f"{message}; keeping the larger, nose at x = {person.keypoints[0, 0]:.0f} px",
            stacklevel=2,
        )
    body = visible_body_keypoints(person, height, width)
    if len(body) < needed:
        seen = ", ".join(KEYPOINT_NAMES[i] for i in body) or "none"
        raise InputError(
            f"{name}: too little body in view for a body photo: visible body "
            f"keypoints (shoulders down): {seen}; at least {needed} are needed "
            "(a face or head-and-shoulders close-up is not enough)"
        )
    if not (person.mask > 0.5).any():
        raise InputError(f"{name}: a person was found but the segmentation mask is empty")
    return person._replace(count=len(found))
