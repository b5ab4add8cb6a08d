"""Write tests/fixtures/bsdf_golden.json: both BSDF forms at 20 fixed configurations, in float64.

The reference here is an independent, scalar, pure-Python transcription of
docs/conventions.md#the-bsdf (no JAX, no `bsdf` import): the half vector is normalised explicitly,
every term is written out as printed. tests/test_bsdf.py compares `bsdf.hafmat_bsdf` /
`bsdf.disney_bsdf` against it to 1e-10.

Usage: python -m tools.make_bsdf_golden [OUT.json]
"""

import json
import math
import pathlib
import random
import sys

OUT = pathlib.Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "bsdf_golden.json"


def _dot(a, b):
    return sum(x * y for x, y in zip(a, b))


def _normalize(a):
    length = math.sqrt(_dot(a, a))
    return [x / length for x in a]


def _schlick(x):
    return (1.0 - x) ** 5


def reference(normal, diffuse, roughness, specular, sss, wi, wo):
    """docs/conventions.md#the-bsdf for one configuration: (hafmat_bsdf, disney_bsdf), each a list
    of 3 floats."""
    cos_in_signed, cos_out_signed = _dot(normal, wi), _dot(normal, wo)
    if cos_in_signed <= 0.0 or cos_out_signed <= 0.0:
        return [0.0] * 3, [0.0] * 3
    ni, no = min(cos_in_signed, 1.0), min(cos_out_signed, 1.0)
    h = _normalize([a + b for a, b in zip(wi, wo)])
    ho = min(max(_dot(h, wo), 0.0), 1.0)
    nh = min(max(_dot(normal, h), 0.0), 1.0)
    r = roughness

    fd90 = 0.5 + 2.0 * r * ho * ho
    f_d = (1.0 + (fd90 - 1.0) * _schlick(ni)) * (1.0 + (fd90 - 1.0) * _schlick(no))
    fss90 = r * ho * ho
    f_ss = (1.0 + (fss90 - 1.0) * _schlick(ni)) * (1.0 + (fss90 - 1.0) * _schlick(no))
    base = [d / math.pi * f_d for d in diffuse]
    fsss = [1.25 * d / math.pi * (f_ss * (1.0 / max(ni + no, 1e-4) - 0.5) + 0.5) for d in diffuse]

    fresnel = specular + (1.0 - specular) * _schlick(ho)
    alpha = max(1e-4, r * r)
    distribution = alpha**2 / (math.pi * (nh * nh * (alpha**2 - 1.0) + 1.0) ** 2)
    alpha_g = max(1e-4, ((r + 1.0) / 2.0) ** 2)

    def smith_lambda(x):
        return (math.sqrt(1.0 + alpha_g**2 * (1.0 - x * x) / max(x * x, 1e-8)) - 1.0) / 2.0

    masking = 1.0 / (1.0 + smith_lambda(ni)) / (1.0 + smith_lambda(no))
    numerator = fresnel * distribution * masking

    diffuse_mix = [(1.0 - sss) * b + sss * f for b, f in zip(base, fsss)]
    hafmat = [x * no + numerator / (4.0 * max(ni, 1e-4)) for x in diffuse_mix]
    disney = [x + numerator / (4.0 * max(ni, 1e-4) * max(no, 1e-4)) for x in diffuse_mix]
    return hafmat, disney


def _random_unit(rng, min_z):
    while True:
        v = [rng.gauss(0.0, 1.0) for _ in range(3)]
        v = _normalize(v)
        if v[2] > min_z:
            return v


def configurations():
    """20 configurations: hand-picked special cases, then seeded random ones."""
    z = [0.0, 0.0, 1.0]
    tilted = _normalize([0.3, -0.2, 0.9])
    cases = [
        # normal incidence, mid roughness, no subsurface
        dict(normal=z, diffuse=[0.5, 0.4, 0.3], roughness=0.5, specular=0.04, sss=0.0, wi=z, wo=z),
        # normal incidence, full subsurface
        dict(normal=z, diffuse=[0.8, 0.6, 0.5], roughness=0.3, specular=0.5, sss=1.0, wi=z, wo=z),
        # roughness 0 (alpha clamp) off the mirror direction, and roughness 1
        dict(
            normal=z,
            diffuse=[0.2, 0.7, 0.1],
            roughness=0.0,
            specular=1.0,
            sss=0.5,
            wi=_normalize([0.5, 0.0, 1.0]),
            wo=_normalize([-0.4, 0.1, 1.0]),
        ),
        dict(
            normal=tilted,
            diffuse=[0.9, 0.9, 0.9],
            roughness=1.0,
            specular=0.0,
            sss=0.25,
            wi=_normalize([0.6, 0.3, 0.7]),
            wo=z,
        ),
        # grazing light
        dict(
            normal=z,
            diffuse=[0.4, 0.3, 0.2],
            roughness=0.7,
            specular=0.2,
            sss=0.6,
            wi=_normalize([1.0, 0.0, 0.02]),
            wo=z,
        ),
        # light below the horizon, and camera below the horizon: exactly 0
        dict(
            normal=tilted,
            diffuse=[0.5, 0.5, 0.5],
            roughness=0.5,
            specular=0.5,
            sss=0.5,
            wi=_normalize([0.2, 0.1, -0.5]),
            wo=z,
        ),
        dict(
            normal=_normalize([0.0, 0.95, -0.3]),
            diffuse=[0.5, 0.5, 0.5],
            roughness=0.5,
            specular=0.5,
            sss=0.5,
            wi=_normalize([0.0, 1.0, 0.2]),
            wo=z,
        ),
        # wi = wo off the normal (back-scattering)
        dict(
            normal=tilted,
            diffuse=[0.3, 0.6, 0.9],
            roughness=0.4,
            specular=0.1,
            sss=0.3,
            wi=_normalize([-0.3, 0.4, 0.8]),
            wo=_normalize([-0.3, 0.4, 0.8]),
        ),
    ]
    rng = random.Random(20261213)
    while len(cases) < 20:
        case = dict(
            normal=_random_unit(rng, 0.3),
            diffuse=[rng.uniform(0.0, 1.0) for _ in range(3)],
            roughness=rng.uniform(0.05, 1.0),
            specular=rng.uniform(0.0, 1.0),
            sss=rng.uniform(0.0, 1.0),
            wi=_random_unit(rng, 0.1),
            wo=z if len(cases) % 2 else _random_unit(rng, 0.1),
        )
        # Random cases exercise the lobes, so keep both directions above the horizon.
        if min(_dot(case["normal"], case["wi"]), _dot(case["normal"], case["wo"])) > 0.05:
            cases.append(case)
    return cases


def main(argv):
    out = pathlib.Path(argv[1]) if len(argv) > 1 else OUT
    records = []
    for case in configurations():
        hafmat, disney = reference(**case)
        records.append({**case, "hafmat_bsdf": hafmat, "disney_bsdf": disney})
    payload = {
        "about": "docs/conventions.md#the-bsdf: BSDF values (float64, pure Python), "
        "tools/make_bsdf_golden.py",
        "configurations": records,
    }
    out.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"wrote {len(records)} configurations to {out}")


if __name__ == "__main__":
    main(sys.argv)
