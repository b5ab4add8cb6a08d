"""Model configurations: the `ModelConfig` dataclass, presets and the Table 2 ablations.

A `ModelConfig` is frozen and hashable, so it is a static argument under `jax.jit`. Presets give
the network sizes (`paper`, `small`, `tiny`); ablations are named edits applied on top of any
preset, never code forks (docs/model.md#the-network).
"""

import dataclasses

from hafmat_jax import dinov2, guidance
from hafmat_jax.errors import InputError

PAPER_WIDTHS = (64, 128, 128, 128, 512, 512, 1024, 1024)
"""Channel widths of the eight encoder blocks (paper §3)."""

PRIOR_HEADS: tuple[str, ...] = ("paper", "residual")
"""`ModelConfig.prior_head` values: the paper's heads, or the prior-residual head."""

NUM_BLOCKS = 8
RESOLUTION_MULTIPLE = 2 ** (NUM_BLOCKS - 1)
"""H and W must be divisible by this: block 8 is at H/128."""


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Shape and variant of a HAFMat network.

    Attributes:
        name: a label (preset name, plus "+ablation" for ablated configs).
        widths: the 8 block widths of the encoders (the decoders mirror them).
        resolution: the training/inference resolution the preset is meant for (the model runs at
            any H, W divisible by 128).
        gn_groups: GroupNorm groups; a block of C channels uses min(gn_groups, C), which must
            divide C.
        heads: attention heads of the deep fusion (eq. 8); must divide widths[7].
        use_guidance: False for w/o Guid (no guidance encoder, no fusion).
        use_maffm: MAFFM at blocks 2 and 5 and MHA at block 8; False for w/o MAFFM (the deep
            guidance features are concatenated with encoder block 8 instead).
        use_dino: DinoV2 features fused at the bottleneck.
        dino: the DinoV2 ViT shape (required when use_dino).
        dino_resolution: side of the square DinoV2 input, a multiple of the ViT's patch (14).
        components: guidance component names (in `guidance.COMPONENTS` order).
        remat: wrap each block in `jax.checkpoint` (less activation memory in training).
        deep_residual: eq. 8 with a residual, ``x + MHA(x, g, g)``; False (the default) is eq. 8
            as printed, where the attention output replaces x.
        prior_head: "paper" (the default: conv3x3 + sigmoid heads, as printed) or "residual" (a
            labelled deviation: each map with priors is a zero-initialised correction on a fixed
            blend of them; `hafmat_jax.prior_head`).
    """

    name: str
    widths: tuple[int, ...]
    resolution: int
    gn_groups: int = 32
    heads: int = 8
    use_guidance: bool = True
    use_maffm: bool = True
    use_dino: bool = True
    dino: dinov2.DinoConfig | None = None
    dino_resolution: int = 518
    components: tuple[str, ...] = tuple(guidance.COMPONENTS)
    remat: bool = False
    deep_residual: bool = False
    prior_head: str = "paper"

    def __post_init__(self):
        widths = tuple(self.widths)
        if len(widths) != NUM_BLOCKS or not all(isinstance(w, int) and w > 0 for w in widths):
            raise InputError(f"ModelConfig.widths: need {NUM_BLOCKS} positive ints, got {widths}")
        object.__setattr__(self, "widths", widths)
        object.__setattr__(self, "components", guidance.check_names(self.components))
        if self.resolution <= 0 or self.resolution % RESOLUTION_MULTIPLE:
            raise InputError(
                f"ModelConfig.resolution: {self.resolution} is not a positive multiple of "
                f"{RESOLUTION_MULTIPLE}"
            )
        if self.gn_groups < 1:
            raise InputError(f"ModelConfig.gn_groups: must be positive, got {self.gn_groups}")
        for width in widths:
            groups = group_count(self, width)
            if width % groups:
                raise InputError(
                    f"ModelConfig.widths: width {width} is not divisible by its {groups} GroupNorm "
                    "groups"
                )
        if self.heads < 1 or widths[-1] % self.heads:
            raise InputError(
                f"ModelConfig.heads: {self.heads} does not divide the deep width {widths[-1]}"
            )
        if self.prior_head not in PRIOR_HEADS:
            raise InputError(
                f"ModelConfig.prior_head: unknown head {self.prior_head!r} (valid: "
                f"{', '.join(PRIOR_HEADS)})"
            )
        if self.use_guidance and not self.components:
            raise InputError("ModelConfig.components: use_guidance needs at least one component")
        if self.use_dino:
            if self.dino is None:
                raise InputError("ModelConfig.dino: use_dino needs a DinoConfig")
            if self.dino_resolution <= 0 or self.dino_resolution % self.dino.patch:
                raise InputError(
                    f"ModelConfig.dino_resolution: {self.dino_resolution} is not a positive "
                    f"multiple of the DinoV2 patch {self.dino.patch}"
                )


def group_count(cfg: ModelConfig, channels: int) -> int:
    """GroupNorm groups of a block with `channels` channels: min(cfg.gn_groups, channels)."""
    return min(cfg.gn_groups, channels)


def _paper() -> ModelConfig:
    return ModelConfig(
        name="paper", widths=PAPER_WIDTHS, resolution=512, dino=dinov2.VITB14, dino_resolution=518
    )


def _small(with_dino: bool) -> ModelConfig:
    return ModelConfig(
        name="small",
        widths=tuple(width // 8 for width in PAPER_WIDTHS),
        resolution=256,
        use_dino=with_dino,
        dino=dinov2.VITB14 if with_dino else None,
        dino_resolution=252,
    )


def _tiny(with_dino: bool) -> ModelConfig:
    return ModelConfig(
        name="tiny",
        widths=(8, 8, 8, 8, 16, 16, 16, 16),
        resolution=128,
        use_dino=with_dino,
        dino=dinov2.TINY if with_dino else None,
        dino_resolution=56,
    )


PRESETS: tuple[str, ...] = ("paper", "small", "tiny")

ABLATIONS: tuple[str, ...] = (
    "full",
    "wo_guid",
    "wo_pguid",
    "wo_maffm",
    "wo_dino",
    "wo_hm",
    "wo_afhr",
)
"""The Table 2 variants; "full" is the unablated model."""

VARIANTS: tuple[str, ...] = (*ABLATIONS, "eq8_residual", "wo_mprior")
"""Every name `ablation` accepts: the Table 2 variants plus study rows beyond the paper
("eq8_residual": eq. 8 with a residual, `ModelConfig.deep_residual`; "wo_mprior": no material
priors, the guidance a photo can get without the two material networks: image, P-Nor, DensePose)."""

ABLATION_LABELS: dict[str, str] = {
    "full": "HAFMat (full)",
    "wo_guid": "w/o Guid",
    "wo_pguid": "w/o P-Guid",
    "wo_maffm": "w/o MAFFM",
    "wo_dino": "w/o DinoV2",
    "wo_hm": "w/o HM",
    "wo_afhr": "w/o AFHR",
    "eq8_residual": "eq. 8 + residual",
    "wo_mprior": "w/o material priors",
}
"""Table row label of each of `VARIANTS`."""


def preset(name: str, with_dino: bool | None = None) -> ModelConfig:
    """A preset configuration.

    Args:
        name: "paper" (paper widths, 512², DinoV2 ViT-B/14 at 518), "small" (widths / 8, 256², no
            DinoV2 unless `with_dino`; then ViT-B/14 at 252) or "tiny" (tests: 128², widths
            (8, 8, 8, 8, 16, 16, 16, 16), a 2-layer 32-wide ViT at 56 when DinoV2 is on).
        with_dino: override whether DinoV2 is used; None keeps the preset's default (on for paper
            and tiny, off for small).

    Returns:
        The ModelConfig.

    Raises:
        InputError: an unknown preset name (the message lists the valid ones).
    """
    if name == "paper":
        cfg = _paper()
        return (
            cfg
            if with_dino in (None, True)
            else dataclasses.replace(cfg, use_dino=False, dino=None)
        )
    if name == "small":
        return _small(bool(with_dino))
    if name == "tiny":
        return _tiny(True if with_dino is None else with_dino)
    raise InputError(f"preset: unknown preset {name!r} (valid: {', '.join(PRESETS)})")


def ablation(cfg: ModelConfig, name: str) -> ModelConfig:
    """Applies a Table 2 ablation (docs/model.md#the-network) to a config.

    Args:
        cfg: any ModelConfig (usually a preset).
        name: one of `VARIANTS`: "full" (unchanged), "wo_guid" (no guidance encoder, no fusion),
            "wo_pguid" (guidance = the image only), "wo_maffm" (deep guidance features concatenated
            with encoder block 8, no MAFFM/MHA), "wo_dino", "wo_hm" (drop the five hm_* maps),
            "wo_afhr" (drop the four afhr_* maps), "eq8_residual" (`deep_residual=True`; the
            same params as full), "wo_mprior" (drop both priors' maps: image, P-Nor, DensePose).

    Returns:
        The ablated ModelConfig, named "<cfg.name>+<name>" (cfg itself for "full").

    Raises:
        InputError: an unknown ablation name (the message lists the valid ones).
    """
    if name not in VARIANTS:
        raise InputError(f"ablation: unknown ablation {name!r} (valid: {', '.join(VARIANTS)})")
    if name == "full":
        return cfg
    changes: dict = {"name": f"{cfg.name}+{name}"}
    if name == "wo_guid":
        changes.update(use_guidance=False, components=())
    elif name == "wo_pguid":
        changes.update(components=("image",) if cfg.use_guidance else ())
    elif name == "wo_maffm":
        changes.update(use_maffm=False)
    elif name == "wo_dino":
        changes.update(use_dino=False, dino=None)
    elif name == "eq8_residual":
        changes.update(deep_residual=True)
    elif name == "wo_mprior":
        dropped = (*guidance.HM_COMPONENTS, *guidance.AFHR_COMPONENTS)
        changes.update(components=tuple(c for c in cfg.components if c not in dropped))
    else:
        dropped = guidance.HM_COMPONENTS if name == "wo_hm" else guidance.AFHR_COMPONENTS
        changes.update(components=tuple(c for c in cfg.components if c not in dropped))
    return dataclasses.replace(cfg, **changes)


def to_dict(cfg: ModelConfig) -> dict:
    """A JSON-ready dict of a config (lists for tuples, the DinoConfig as a dict or None)."""
    data = dataclasses.asdict(cfg)
    data["widths"] = list(cfg.widths)
    data["components"] = list(cfg.components)
    data["dino"] = None if cfg.dino is None else dataclasses.asdict(cfg.dino)
    return data


def from_dict(data: dict) -> ModelConfig:
    """The inverse of `to_dict`: `from_dict(to_dict(cfg)) == cfg`, also through JSON.

    Raises:
        InputError: unknown or missing fields, or values the config rejects.
    """
    if not isinstance(data, dict):
        raise InputError(f"model config: expected a dict, got {type(data).__name__}")
    fields = {field.name for field in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise InputError(f"model config: unknown field(s) {', '.join(unknown)}")
    values = dict(data)
    if "widths" in values:
        values["widths"] = tuple(values["widths"])
    if "components" in values:
        values["components"] = tuple(values["components"])
    if values.get("dino") is not None:
        try:
            values["dino"] = dinov2.DinoConfig(**values["dino"])
        except TypeError as error:
            raise InputError(f"model config: bad dino field ({error})") from None
    try:
        return ModelConfig(**values)
    except TypeError as error:
        raise InputError(f"model config: {error}") from None
