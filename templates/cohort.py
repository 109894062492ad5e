"""The subjects of a cohort: size, density and shape drawn from a patient's seed.

:class:`CohortSubjects` is what ``phantomgen population`` hands the cohort runner (which
may not import this package): ``draw(seed)`` gives a patient's plain-data parameters and
``make(draw)`` the uncompressed subject phantom.  It is plain data, so dask sends it to
workers on other machines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from phantomgen.core.phantom import SurfacePhantom
from templates.sampling import (
    BIRADS_VGF_BOUNDS,
    DEFAULT_MODEL,
    SamplingError,
    draw_size_density,
)

_CLASSES = ("a", "b", "c", "d")


@dataclass(frozen=True)
class CohortSubjects:
    """How a cohort's subjects are drawn and made: the spec's ``[subject]`` table.

    Every field is given (``CohortSubjects(**asdict(spec.subject))``); the defaults and
    their checks live in one place, :class:`phantomgen.population.spec.SubjectSection`.

    Parameters
    ----------
    generator : {"template", "synthetic"}
    size_density : {"joint", "birads"}
    birads_mix : dict of str to float
        Class weights for ``size_density = "birads"``.
    volume_ml, glandular_fraction : (float, float)
        Truncation ranges of the draw.
    shape : {"drawn", "mean"}
    voxel_mm : float or None
    """

    generator: str
    size_density: str
    birads_mix: dict
    volume_ml: tuple
    glandular_fraction: tuple
    shape: str
    voxel_mm: float | None

    def __post_init__(self):
        if self.size_density != "birads":
            return
        lo, hi = self.glandular_fraction
        for c in _CLASSES:
            a, b = BIRADS_VGF_BOUNDS[c]
            if self.birads_mix.get(c, 0.0) > 0 and not (a < hi and lo < b):
                raise SamplingError(
                    f"[subject] birads_mix gives class {c!r} (VGF {a:g}-{b:g}) a weight, but "
                    f"[subject] glandular_fraction = [{lo:g}, {hi:g}] excludes it; widen the "
                    f"range or set {c} = 0"
                )

    def draw(self, seed: int) -> dict:
        """One patient's subject parameters from its seed (JSON-able).

        Returns
        -------
        dict
            ``volume_ml``, ``glandular_fraction``, ``birads`` (the class its VGF falls in),
            ``volume_quantile`` (of the volume under the population size model, for the
            Yaffe thickness rule), ``shape`` ("drawn" / "mean"), ``seed`` (of the shape
            and texture), ``generator``, ``voxel_mm``.
        """
        rng = np.random.default_rng(seed)
        birads = None
        if self.size_density == "birads":
            weights = np.array([self.birads_mix.get(c, 0.0) for c in _CLASSES], float)
            birads = str(rng.choice(list(_CLASSES), p=weights / weights.sum()))
        draw = draw_size_density(
            rng,
            birads=birads,
            volume_range_ml=tuple(self.volume_ml),
            vgf_range=tuple(self.glandular_fraction),
        )
        z = (math.log(draw.volume_ml) - DEFAULT_MODEL.mu_ln_volume) / DEFAULT_MODEL.sigma_ln_volume
        voxel = self.voxel_mm or (1.0 if self.generator == "template" else 0.5)
        return {
            "generator": self.generator,
            "volume_ml": float(draw.volume_ml),
            "glandular_fraction": float(draw.glandular_fraction),
            "birads": draw.birads,
            "volume_quantile": 0.5 * math.erfc(-z / math.sqrt(2.0)),
            "shape": self.shape,
            "seed": int(rng.integers(2**31)),
            "voxel_mm": float(voxel),
        }

    def make(self, draw: dict) -> SurfacePhantom:
        """The uncompressed subject of :meth:`draw`'s parameters."""
        if draw["generator"] == "template":
            from templates import DEFAULT_REQUEST, morph

            request = replace(
                DEFAULT_REQUEST,
                volume_ml=draw["volume_ml"],
                glandular_fraction=draw["glandular_fraction"],
                seed=draw["seed"],
                shape=None if draw["shape"] == "drawn" else (),
                voxel_mm=draw["voxel_mm"],
            )
            return morph(request)
        from phantomgen.subject.synth import (
            SubjectParams,
            default_subject_params,
            synthesize_phantom,
        )

        fixed = {"volume_ml": draw["volume_ml"], "glandular_fraction": draw["glandular_fraction"]}
        if draw["shape"] == "drawn":
            params = SubjectParams.draw(draw["seed"], **fixed)
        else:
            params = replace(default_subject_params(), **fixed)
        return synthesize_phantom(params, voxel_mm=draw["voxel_mm"], seed=draw["seed"])
