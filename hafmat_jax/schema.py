"""One schema for every map the project reads, writes, predicts or feeds the network.

The five material maps and their encodings come from `bsdf.maps` (the shader library decodes them
on its own, so they are defined there and re-exported here); this module adds the guidance
components, the relighting conditions and the dataset's file names. Every other module imports
these names instead of spelling them.
"""

from bsdf.maps import (
    MAP_CHANNELS,
    MAP_NAMES,
    decode_normal,
    encode_normal,
    encoded_from_materials,
    materials_from_encoded,
    materials_from_maps,
)

# -------------------------------------------------------------------------------------------------
# Guidance (paper §3, "Guidance Maps"; docs/model.md#the-network)

GUIDANCE_COMPONENTS: dict[str, int] = {
    "image": 3,
    "pnor": 3,
    "densepose": 3,
    "hm_normal": 3,
    "hm_diffuse": 3,
    "hm_roughness": 1,
    "hm_specular": 1,
    "hm_sss": 1,
    "afhr_normal": 3,
    "afhr_diffuse": 3,
    "afhr_roughness": 1,
    "afhr_specular": 1,
}
"""Component name -> channels, in the order the guidance encoder concatenates them (26 in all)."""

GUIDANCE_ENCODINGS: dict[str, str] = {
    "image": "srgb",
    "pnor": "normal",
    "densepose": "densepose",
    "hm_normal": "normal",
    "hm_diffuse": "srgb",
    "hm_roughness": "linear",
    "hm_specular": "linear",
    "hm_sss": "linear",
    "afhr_normal": "normal",
    "afhr_diffuse": "srgb",
    "afhr_roughness": "linear",
    "afhr_specular": "linear",
}
"""How each component is stored: "normal" (n+1)/2, "srgb", "linear", or "densepose" (I/24, U, V)."""

PRIOR_SOURCES: tuple[str, ...] = ("hm", "afhr")
"""The two material estimators whose predictions are priors: HumanMaterial and AFHR."""

HM_COMPONENTS: tuple[str, ...] = tuple(n for n in GUIDANCE_COMPONENTS if n.startswith("hm_"))
"""The five HumanMaterial prior maps (dropped by the w/o HM ablation)."""

AFHR_COMPONENTS: tuple[str, ...] = tuple(n for n in GUIDANCE_COMPONENTS if n.startswith("afhr_"))
"""The four AFHR prior maps (dropped by the w/o AFHR ablation; AFHR predicts no SSS)."""

GUIDANCE_FILES: tuple[str, ...] = tuple(n for n in GUIDANCE_COMPONENTS if n != "image")
"""Guidance components stored as files in a sample's `guidance/` folder (the photo is `image`)."""

# -------------------------------------------------------------------------------------------------
# Relighting conditions (Table 1 columns; docs/data.md#dataset-layout)

ENVMAP_NAMES: tuple[str, ...] = ("real_1", "real_2", "real_3", "real_4", "syn")
"""The five relighting environments, in Table 1 order."""

RELIT_NAMES: tuple[str, ...] = ("point", *ENVMAP_NAMES)
"""Every relighting condition of Table 1: the point light, then the environments."""

# -------------------------------------------------------------------------------------------------
# Dataset layout (docs/data.md#dataset-layout)

DATASET_FORMAT = "hafmat-dataset/1"
SPLITS: tuple[str, ...] = ("train", "test")
META_FILE = "meta.json"
ENVMAP_DIR = "envmaps"
GUIDANCE_DIR = "guidance"
IMAGE = "image"
MASK = "mask"
MAP_EXTENSIONS: tuple[str, ...] = (".png", ".exr")


def relit_name(condition: str) -> str:
    """The sample file stem of a relit ground truth: "point" -> "relit_point"."""
    return f"relit_{condition}"


# Stored channels of every per-sample file stem ("relit_*" are colour images).
FILE_CHANNELS: dict[str, int] = {
    IMAGE: 3,
    MASK: 1,
    **MAP_CHANNELS,
    **{relit_name(name): 3 for name in RELIT_NAMES},
    **{name: GUIDANCE_COMPONENTS[name] for name in GUIDANCE_FILES},
}
"""Channels of every file stem a sample folder may hold."""

__all__ = [
    "AFHR_COMPONENTS",
    "DATASET_FORMAT",
    "ENVMAP_DIR",
    "ENVMAP_NAMES",
    "FILE_CHANNELS",
    "GUIDANCE_COMPONENTS",
    "GUIDANCE_DIR",
    "GUIDANCE_ENCODINGS",
    "GUIDANCE_FILES",
    "HM_COMPONENTS",
    "IMAGE",
    "MAP_CHANNELS",
    "MAP_EXTENSIONS",
    "MAP_NAMES",
    "MASK",
    "META_FILE",
    "PRIOR_SOURCES",
    "RELIT_NAMES",
    "SPLITS",
    "decode_normal",
    "encode_normal",
    "encoded_from_materials",
    "materials_from_encoded",
    "materials_from_maps",
    "relit_name",
]
