"""A dedicated breast CT simulator for validating segmentation on known truth.

:func:`simulate_ct` turns a synthetic subject's label volume into a breast CT
volume with the artefacts the seed (Li, Segars et al., Med Phys 36(7) 2009)
corrects for before it segments, in five vectorised steps:

1. **Partial volume.**  Each label gets a CT number (:class:`CTSimParams`); the
   value image is box-integrated onto the CT grid (exact overlap of each CT
   voxel with the label voxels, separable per axis), so a CT voxel straddling a
   boundary holds the volume-weighted mean.  The breast fraction (labels >= 1)
   is resampled the same way.
2. **Cupping** (seed, "Scatter correction"): a circularly symmetric additive
   profile in every CT slice, ``c(x) = a x² + b x`` with the seed's
   ``a = 0.13, b = -0.64``; with the adipose level at the seed's constant term
   (9858) the adipose signal follows the seed's ``0.13x² − 0.64x + 9858``
   exactly.  ``x`` is the distance from the slice's breast centroid scaled so
   that the breast's radius maps to ``cupping_x_edge`` (50 by default), either
   the chest-wall radius for all slices (``cupping_scale="breast"``: one
   profile for every slice, as the seed applies its averaged polynomial to each
   slice) or each slice's own radius (``"slice"``).  It is weighted by the
   breast fraction, so air stays at the air level.
3. **Blur**: a Gaussian PSF of ``psf_fwhm_mm``, separable, with pixel-integrated
   kernel weights (:func:`gaussian_kernel`), boundary mode ``nearest``.
4. **Noise**: white Gaussian, standard deviation falling linearly from
   ``noise_sigma_chest_wall`` at the chest wall (x = 0) to ``noise_sigma_nipple``
   at the breast's tip, constant beyond (:func:`noise_sigma`); seeded, so the
   same seed gives identical bytes.
5. **Record**: parameters, seed, software version, the slice centres and radii
   used for the cupping in ``metadata``.

Geometry.  The patient lies prone and the gantry turns in the horizontal plane
(seed, "Breast CT data"): the reconstructed slices are coronal, perpendicular
to the chest-wall-to-nipple axis -- planes of constant x in the phantom frame.
The CT volume stays in the phantom frame and array order (z, y, x), so it
overlays the truth labels; the slice axis is array axis 2 and
``spacing_mm = (dz, dy, dx) = (0.25, 0.25, 0.5)`` is the seed's 250 µm in-plane
pixel and 500 µm slice thickness.  ``metadata["slice_axis"] == 2``.

CT-number scale (assumed, see ``docs/ct.md``).  The seed gives one number, the
adipose level 9858 at the slice centre.  We read the scale as HU + 10000 (air
9000, water 10000) and take the tissue values from ICRU-44 / Hammerstein
attenuation at an effective energy of 48 keV, the energy at which adipose is at
-142 HU: glandular 10015, skin 10068; the FGT classes are mixtures linear in
their glandular fraction (0.25, 0.75, 1.0).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage, sparse

from phantomgen.core.errors import PhantomgenError
from phantomgen.core.phantom import LabelVolume, label_values
from phantomgen.core.version import __version__
from phantomgen.subject.ctvolume import CTVolume, write_ct


class CTSimulationError(PhantomgenError):
    """A breast-CT simulation setting that cannot be used."""

__all__ = [
    "CTSimParams",
    "cupping_profile",
    "gaussian_blur",
    "gaussian_kernel",
    "noise_sigma",
    "resample_box",
    "simulate_ct",
    "simulate_ct_file",
    "tissue_values",
]

#: Glandular fraction of each seed class used for the CT number (linear mixture).
_GLANDULAR_FRACTION = {3: 0.25, 4: 0.75, 5: 1.0}

_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


@dataclass(frozen=True)
class CTSimParams:
    """Parameters of :func:`simulate_ct` (CT numbers in the seed's units, lengths in mm).

    Parameters
    ----------
    spacing_mm : (3,) float
        CT voxel size (dz, dy, dx); slices are planes of constant x.  Seed: 768 x 768
        images at 250 µm in plane, 500 µm slices.
    air, adipose, glandular, skin : float
        CT numbers of the pure tissues.  ``adipose`` is the seed's 9858; the others
        are assumed (module docstring).
    cupping_coeffs : (2,) float
        ``(a, b)`` of the additive profile ``a x² + b x`` (seed: 0.13, -0.64).
    cupping_x_edge : float
        The profile's ``x`` at the breast radius (assumed 50: the seed's ``x`` read as
        mm for a 10 cm breast).
    cupping_scale : {"breast", "slice"}
        Normalise the radius by the chest-wall (largest) slice radius for every slice,
        or by each slice's own radius.
    psf_fwhm_mm : (3,) float
        Gaussian PSF FWHM along (z, y, x): 0.5 mm in plane, 1.0 mm across slices
        (assumed: two voxels).  0 disables the blur along that axis.
    noise_sigma_chest_wall, noise_sigma_nipple : float
        Noise standard deviation per voxel at x = 0 and at the breast tip (assumed).
    """

    spacing_mm: tuple[float, float, float] = (0.25, 0.25, 0.5)
    air: float = 9000.0
    adipose: float = 9858.0
    glandular: float = 10015.0
    skin: float = 10068.0
    cupping_coeffs: tuple[float, float] = (0.13, -0.64)
    cupping_x_edge: float = 50.0
    cupping_scale: str = "breast"
    psf_fwhm_mm: tuple[float, float, float] = (0.5, 0.5, 1.0)
    noise_sigma_chest_wall: float = 50.0
    noise_sigma_nipple: float = 25.0

    def __post_init__(self):
        sp = tuple(float(s) for s in self.spacing_mm)
        if len(sp) != 3 or not all(math.isfinite(s) and s > 0 for s in sp):
            raise CTSimulationError(f"spacing_mm must be 3 positive values, got {self.spacing_mm}")
        fw = tuple(float(s) for s in self.psf_fwhm_mm)
        if len(fw) != 3 or not all(math.isfinite(s) and s >= 0 for s in fw):
            raise CTSimulationError(f"psf_fwhm_mm must be 3 values >= 0, got {self.psf_fwhm_mm}")
        cc = tuple(float(c) for c in self.cupping_coeffs)
        if len(cc) != 2 or not all(math.isfinite(c) for c in cc):
            raise CTSimulationError(
                f"cupping_coeffs must be 2 finite values, got {self.cupping_coeffs}"
            )
        if self.cupping_scale not in ("breast", "slice"):
            raise CTSimulationError(
                f"cupping_scale must be 'breast' or 'slice', got {self.cupping_scale!r}"
            )
        if not self.cupping_x_edge > 0:
            raise CTSimulationError(f"cupping_x_edge must be positive, got {self.cupping_x_edge}")
        for name in ("noise_sigma_chest_wall", "noise_sigma_nipple"):
            if not getattr(self, name) >= 0:
                raise CTSimulationError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("air", "adipose", "glandular", "skin"):
            if not math.isfinite(getattr(self, name)):
                raise CTSimulationError(f"{name} must be finite, got {getattr(self, name)}")
        object.__setattr__(self, "spacing_mm", sp)
        object.__setattr__(self, "psf_fwhm_mm", fw)
        object.__setattr__(self, "cupping_coeffs", cc)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def tissue_values(params: CTSimParams) -> dict[int, float]:
    """CT number of each seed class (label value -> CT number)."""
    p = params
    out = {0: p.air, 1: p.skin, 2: p.adipose}
    for k, g in _GLANDULAR_FRACTION.items():
        out[k] = p.adipose + g * (p.glandular - p.adipose)
    return out


def cupping_profile(x, params: CTSimParams) -> np.ndarray:
    """The additive cupping ``a x² + b x`` at normalised radius ``x`` (same shape, float64)."""
    a, b = params.cupping_coeffs
    x = np.asarray(x, dtype=np.float64)
    return a * x * x + b * x


def noise_sigma(x_mm, breast_length_mm: float, params: CTSimParams) -> np.ndarray:
    """Noise standard deviation at phantom-frame depth ``x_mm`` (any shape, float64).

    ``σ(x) = σ_cw + (σ_nipple − σ_cw) · clip(x / L, 0, 1)`` with ``L`` the
    chest-wall-to-tip distance: noisier towards the chest wall, as the seed
    reports for its projections ("the noise is larger toward the chest wall").
    """
    p = params
    t = np.clip(np.asarray(x_mm, dtype=np.float64) / max(float(breast_length_mm), 1e-9), 0, 1)
    return p.noise_sigma_chest_wall + (p.noise_sigma_nipple - p.noise_sigma_chest_wall) * t


# --------------------------------------------------------------------------- resampling


def _overlap_matrix(n_in: int, h_in: float, n_out: int, h_out: float) -> sparse.csr_matrix:
    """(n_out, n_in) fraction of each output box covered by each input box (same start edge)."""
    e_in = np.arange(n_in + 1) * h_in
    e_out = np.arange(n_out + 1) * h_out
    # input boxes overlapping output box i: those with e_in[j+1] > e_out[i] and e_in[j] < e_out[i+1]
    j0 = np.searchsorted(e_in, e_out[:-1], side="right") - 1
    j1 = np.searchsorted(e_in, e_out[1:], side="left")
    j0 = np.clip(j0, 0, n_in)
    j1 = np.clip(j1, 0, n_in)
    counts = np.maximum(j1 - j0, 0)
    rows = np.repeat(np.arange(n_out), counts)
    cols = (
        np.concatenate([np.arange(a, b) for a, b in zip(j0, j1, strict=True)])
        if rows.size
        else (np.zeros(0, dtype=np.int64))
    )
    lo = np.maximum(e_out[rows], e_in[cols])
    hi = np.minimum(e_out[rows + 1], e_in[cols + 1])
    w = np.clip(hi - lo, 0.0, None) / h_out
    return sparse.csr_matrix((w.astype(np.float32), (rows, cols)), shape=(n_out, n_in))


def _apply_axis(a: np.ndarray, m: sparse.csr_matrix, axis: int) -> np.ndarray:
    moved = np.moveaxis(a, axis, 0)
    shape = moved.shape
    out = m @ moved.reshape(shape[0], -1)
    return np.moveaxis(
        np.asarray(out, dtype=np.float32).reshape((m.shape[0],) + shape[1:]), 0, axis
    )


def resample_box(
    image: np.ndarray, spacing_in: tuple, spacing_out: tuple, background: float = 0.0
) -> np.ndarray:
    """Box-integrate a (z, y, x) image onto a grid of ``spacing_out`` with the same start corner.

    The output covers ``ceil(n · h_in / h_out)`` voxels per axis; each output voxel is
    the volume-weighted mean of the input voxels it overlaps, the part outside the
    input counting as ``background``.  Returns float32.
    """
    a = np.asarray(image, dtype=np.float32) - np.float32(background)
    order = []
    for ax in range(3):
        n_in, h_in, h_out = a.shape[ax], float(spacing_in[ax]), float(spacing_out[ax])
        n_out = int(math.ceil(n_in * h_in / h_out - 1e-9))
        order.append((n_out / n_in, ax, n_in, h_in, n_out, h_out))
    for _, ax, n_in, h_in, n_out, h_out in sorted(order):  # shrinking axes first
        if n_in == n_out and abs(h_in - h_out) < 1e-12:
            continue
        a = _apply_axis(a, _overlap_matrix(n_in, h_in, n_out, h_out), ax)
    return a + np.float32(background)


def _resample_box_reference(image, spacing_in, spacing_out, background=0.0):
    """Slow reference for :func:`resample_box`: explicit per-voxel overlap sums (tests only)."""
    image = np.asarray(image, dtype=np.float64)
    n_out = [
        int(math.ceil(image.shape[k] * spacing_in[k] / spacing_out[k] - 1e-9)) for k in range(3)
    ]
    out = np.empty(n_out)

    def weights(k, i):
        lo, hi = i * spacing_out[k], (i + 1) * spacing_out[k]
        w = []
        for j in range(image.shape[k]):
            ov = min(hi, (j + 1) * spacing_in[k]) - max(lo, j * spacing_in[k])
            w.append(max(ov, 0.0) / spacing_out[k])
        return np.array(w)

    for i in np.ndindex(*n_out):
        wz, wy, wx = (weights(k, i[k]) for k in range(3))
        w = wz[:, None, None] * wy[None, :, None] * wx[None, None, :]
        out[i] = (w * image).sum() + (1.0 - w.sum()) * background
    return out


def gaussian_kernel(sigma_vox: float, truncate: float = 4.0) -> np.ndarray:
    """Pixel-integrated Gaussian: ``w_k = Φ((k + ½)/σ) − Φ((k − ½)/σ)``, (2m + 1,) float64.

    Integrating over each pixel (rather than sampling the Gaussian at its centre)
    makes the sampled edge response of a step on a voxel boundary exactly the
    continuous ``Φ(t / σ)``; a sampled kernel would look narrower by Δ²/12 in variance.
    Normalised to sum 1.
    """
    from scipy.special import ndtr

    m = int(math.ceil(truncate * sigma_vox + 0.5))  # the last pixel reaches truncate·σ
    k = np.arange(-m, m + 1, dtype=np.float64)
    w = ndtr((k + 0.5) / sigma_vox) - ndtr((k - 0.5) / sigma_vox)
    return w / w.sum()


def gaussian_blur(values: np.ndarray, fwhm_mm, spacing_mm) -> np.ndarray:
    """Separable Gaussian blur of a (z, y, x) float32 image; FWHM per axis in mm (0: none).

    Boundary mode ``nearest``.  Returns a new float32 array.
    """
    out = np.array(values, dtype=np.float32, copy=True)
    for ax, (f, h) in enumerate(zip(fwhm_mm, spacing_mm, strict=True)):
        if f > 0:
            w = gaussian_kernel(f / _FWHM_PER_SIGMA / h).astype(np.float32)
            out = ndimage.correlate1d(out, w, axis=ax, mode="nearest")
    return out


# --------------------------------------------------------------------------- simulator


def _slice_geometry(breast: np.ndarray, spacing: tuple, origin: tuple):
    """Per x-slice breast centroid (z, y) in mm and equivalent-circle radius (mm); (nx,) each."""
    dz, dy, _ = spacing
    z = origin[0] + dz * np.arange(breast.shape[0])
    y = origin[1] + dy * np.arange(breast.shape[1])
    mask = breast > 0.5
    count = mask.sum(axis=(0, 1)).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        zc = np.einsum("kji,k->i", mask, z, dtype=np.float64) / count
        yc = np.einsum("kji,j->i", mask, y, dtype=np.float64) / count
    radius = np.sqrt(count * dz * dy / np.pi)
    return zc, yc, radius, count > 0


def simulate_ct(
    labels: LabelVolume,
    *,
    seed: int | np.random.Generator | None,
    params: CTSimParams | None = None,
) -> CTVolume:
    """Simulate a dedicated breast CT volume of a labelled subject.

    Parameters
    ----------
    labels : LabelVolume
        Seed classes (0 air, 1 skin, 2 adipose, 3-5 FGT 25/75/100 %), phantom frame
        (chest wall at x = 0, nipple towards +x).  Not modified.
    seed : int, Generator or None
        Noise seed; the same seed and inputs give identical output bytes.
    params : CTSimParams, optional
        Defaults to ``CTSimParams()``.

    Returns
    -------
    CTVolume
        ``values`` (nz, ny, nx) float32 CT numbers on the grid of ``params.spacing_mm``
        covering the label volume's extent (same outer corner), phantom frame,
        identity direction; ``metadata`` records params, seed, version, per-slice
        cupping centres and radii, the breast length and ``slice_axis = 2``.
    """
    p = CTSimParams() if params is None else params
    lab = np.asarray(labels.labels)
    known = tissue_values(p)
    unknown = [int(v) for v in label_values(lab) if int(v) not in known]
    if unknown:
        raise CTSimulationError(
            f"label values {unknown} have no CT number; simulate_ct knows the seed classes "
            f"{sorted(known)}"
        )
    lut = np.zeros(256, dtype=np.float32)
    for k, v in known.items():
        lut[k] = v
    sp_in = labels.spacing_mm
    sp = p.spacing_mm
    origin = tuple(
        o - 0.5 * h_in + 0.5 * h_out
        for o, h_in, h_out in zip(labels.origin_mm, sp_in, sp, strict=True)
    )

    # 1. partial volume
    values = resample_box(lut[lab], sp_in, sp, background=p.air)
    breast = resample_box((lab > 0).astype(np.float32), sp_in, sp, background=0.0)

    # 2. cupping, about each slice's breast centroid
    zc, yc, radius, has = _slice_geometry(breast, sp, origin)
    x_mm = origin[2] + sp[2] * np.arange(values.shape[2])
    length = float(x_mm[has].max() + 0.5 * sp[2]) if has.any() else 0.0
    if has.any() and any(p.cupping_coeffs):
        r_norm = np.where(has, radius, 1.0) if p.cupping_scale == "slice" else radius[has].max()
        scale = np.where(has, p.cupping_x_edge / r_norm, 0.0).astype(np.float32)
        z = (origin[0] + sp[0] * np.arange(values.shape[0])).astype(np.float32)
        y = (origin[1] + sp[1] * np.arange(values.shape[1])).astype(np.float32)
        zc0 = np.where(has, zc, 0.0).astype(np.float32)
        yc0 = np.where(has, yc, 0.0).astype(np.float32)
        a, b = (np.float32(c) for c in p.cupping_coeffs)
        for k in range(values.shape[0]):  # one z row of slices at a time: bounded memory
            xr = np.sqrt((z[k] - zc0)[None, :] ** 2 + (y[:, None] - yc0[None, :]) ** 2) * scale
            values[k] += breast[k] * (a * xr * xr + b * xr)

    # 3. blur
    values = gaussian_blur(values, p.psf_fwhm_mm, sp)

    # 4. noise
    rng = np.random.default_rng(seed)
    sigma = noise_sigma(x_mm, length, p).astype(np.float32)
    if np.any(sigma > 0):
        noise = rng.standard_normal(values.shape, dtype=np.float32)
        noise *= sigma[None, None, :]
        values += noise
        del noise

    meta = {
        "source": "phantomgen.subject.ctsim",
        "software": {"phantomgen": __version__},
        "params": p.to_dict(),
        "seed": seed if isinstance(seed, (int, np.integer)) or seed is None else repr(seed),
        "slice_axis": 2,
        "frame": "phantom (chest wall x = 0, nipple +x); world = phantom frame",
        "tissue_values": {str(k): float(v) for k, v in known.items()},
        "breast_length_mm": length,
        "label_spacing_mm": list(sp_in),
        "slice_centre_zy_mm": [
            [float(a), float(b)] if h else None for a, b, h in zip(zc, yc, has, strict=True)
        ],
        "slice_radius_mm": [float(r) if h else None for r, h in zip(radius, has, strict=True)],
    }
    return CTVolume(values, sp, origin, np.eye(3), meta)


def simulate_ct_file(
    subject_folder: str | Path,
    out_path: str | Path,
    *,
    seed: int | None = 0,
    params: CTSimParams | None = None,
) -> Path:
    """Simulate the CT of a subject folder (``phantom.json`` + label volume) and write it.

    For ``phantomgen ct SUBJECT --out CT.nrrd``.  ``out_path``'s suffix picks the
    format (``.nrrd``, ``.nii``, ``.nii.gz``, ``.mha``).  The subject's provenance
    (its own seed and parameters) is copied into the CT metadata under ``"subject"``.
    Returns the path written.
    """
    from phantomgen.core.folder import read_phantom
    from phantomgen.core.phantom import PhantomFormatError

    phantom = read_phantom(subject_folder, validate=False)
    if phantom.label_volume is None:
        raise PhantomFormatError(
            f"{subject_folder}: the phantom has no label volume; simulate_ct needs one "
            f"(phantomgen synth writes labels.nrrd)"
        )
    ct = simulate_ct(phantom.label_volume, seed=seed, params=params)
    meta = dict(ct.metadata)
    meta["subject"] = {"folder": str(subject_folder), "provenance": phantom.provenance}
    ct = dataclasses.replace(ct, metadata=meta)
    return write_ct(ct, out_path)
