"""MetaDetection on one exposure: cells, the five catalogues, KSB measurement, boosted correction.

docs/method.md section 5. The exposure is split into overlapping cells (a core plus a buffer); each
cell is MetaCalibrated (five images and the correlated-noise fix), detection and the
fixed-weight KSB measurement are redone independently on each of the five images, and a
detection is kept by the cell whose core contains it. Positions for that test are mapped back
through the MetaCalibration shear (which acts about the cell centre, docs/method.md section 10), so a
galaxy near a core boundary is kept by the same cell in all five catalogues. The five catalogues
are never matched.

Detection thresholds and S/N use each image's post-fix noise, averaged over each sheared pair
(:func:`measurement_variance`), so that they do not respond to the MetaCalibration step.

Selection (magnitude, S/N, flags) is not applied here: every detection is written with its flags,
and ``bsm_ml.calibrate.selection`` selects each catalogue on its own rows, so the response
includes the selection.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import warnings
import zlib
from typing import Callable, NamedTuple

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from bsm_ml.catalog import (
    COLUMNS,
    FLAGS,
    MCAL_TYPES,
    SKY_COLUMNS,
    STAR_SIZE_FLOOR,
    TRUTH_COLUMNS,
    chi_out_of_range,
    empty_catalogue,
    t_ratio,
    t_ratio_err,
)
from bsm_ml.exposure import SKY_LEVEL_WARN_SIGMA, Exposure, ExposureError, psf_fwhm_arcsec
from bsm_ml.measure import correct, measure_psf, measure_stamp_arrays
from bsm_ml.measure.moments import MAX_SHIFT_PIX, STAMP_EDGE_NSIGMA
from bsm_ml.metadetect.detection import DetectConfig, cut_stamps, detect_arrays, stamp_size
from bsm_ml.metadetect.masks import fill_masked, mask_flag_radius, masked_neighbour
from bsm_ml.metadetect.metacal import PSF_DFT_SERIES_TOL, MetacalOperator, metacalibrate_many
from bsm_ml.parallel import single_threaded

__all__ = ["MetadetectConfig", "run", "cells", "object_cells", "cell_layout", "exposure_rng",
           "quality_flags", "Cell", "CellPSF", "cell_psf", "size_noise_factor", "PSF_COLUMNS",
           "PSF_EVALUATIONS",
           "check_weight_width", "flag_radius_pix", "WEIGHT_WIDTH_MIN_PIX",
           "WEIGHT_WIDTH_MIN_PSF_FWHM", "weight_width", "SIGMA_W_AUTO_FACTOR",
           "SIGMA_W_AUTO_RULE", "check_sky_level", "check_noise_level",
           "NOISE_RATIO_WARN", "check_psf_size", "PSF_CHECK_SNR_MIN", "PSF_CHECK_MIN_ROWS",
           "PSF_CHECK_N_SIGMA"]

#: Messages of the rules :func:`run` applies (the weight width's ``auto`` rule), at INFO
#: level: the command prints its own notes; a library user enables this logger to see them.
logger = logging.getLogger(__name__)


#: Where a varying PSF model is evaluated (``MetadetectConfig.psf_evaluation``).
PSF_EVALUATIONS = ("local", "centre")

#: Catalogue columns that describe the PSF of a row (the reconvolution PSF of its cell).
PSF_COLUMNS = ("psf_chi1", "psf_chi2", "psf_psm11", "psf_psm22", "psf_T_pix2",
               "psf_r2_arcsec2", "p1", "p2")

#: The weight must span at least this many image pixels (sigma_w / pixel_scale): a narrower
#: one samples a pixel or two and its moments are noise. A wrong PIXSCALE (10x too large on
#: image and PSF) shows up here.
WEIGHT_WIDTH_MIN_PIX = 1.0
#: ... and at least this fraction of the effective PSF's FWHM: a weight narrower than the PSF
#: measures the PSF, and the responsivity R collapses (0.1 for 0.2" on a 0.8" ground PSF).
WEIGHT_WIDTH_MIN_PSF_FWHM = 0.5

#: ``sigma_w_arcsec: auto`` (``--sigma-w auto``): sigma_w_arcsec = SIGMA_W_AUTO_FACTOR x the
#: effective PSF's FWHM at the image centre. About the project's set-ups (Euclid-like 0.2" on
#: a 0.18" effective FWHM; ground 0.6" on 0.74"): wide enough for a responsivity well above
#: zero, narrow enough for the noise.
SIGMA_W_AUTO_FACTOR = 1.0
SIGMA_W_AUTO_RULE = (f"sigma_w_arcsec = {SIGMA_W_AUTO_FACTOR} x the effective PSF FWHM "
                     f"(sigma_w_arcsec: auto, --sigma-w auto)")


@dataclasses.dataclass
class MetadetectConfig:
    """Settings of one MetaDetection run.

    Attributes
    ----------
    step : MetaCalibration shear step gamma (Delta gamma = 2 step).
    target : reconvolution PSF, ``"dilate"`` (the paper's) or ``"gauss"`` (comparison only).
    fixnoise : apply the 90-degree-rotated correlated-noise fix (docs/method.md section 4.5).
    sigma_w_arcsec : weight width in arcsec, or ``"auto"`` (``SIGMA_W_AUTO_RULE``, logged);
        None takes the exposure's ``meta['sigma_w_arcsec']`` (what the simulation set-up
        writes, header BSM SIGMA_W_ARCSEC), and an exposure without one is an error: there is
        no default for foreign data (:func:`weight_width`).
    cells : ``"objects"`` (default) or ``"tiles"``. MetaCalibration shears a cell about its
        centre, and the rotated noise-fix image moves against a galaxy by 4 step |x| between 1p
        and 1m, x being the galaxy's offset from the cell centre; that makes the per-galaxy
        response noisy (docs/method.md 11). ``"objects"`` centres one small cell on every seed
        detected on the original image (detections of the sheared images belong to the cell of
        the nearest seed, a Voronoi tiling fixed by the unsheared data and shared by all five
        types); ``"tiles"`` is a regular grid of cores of ``cell_size`` plus ``cell_buffer``.
    seed_snr_min : sep S/N (on the original image) a seed detection needs to get a cell of its
        own (objects mode). The cells are most of a run's cost; a higher threshold drops the
        cells of fainter seeds and leaves the rows of the remaining cells identical (same
        pixels, noise-fix field and operator), so it changes the measurement only for a
        galaxy the selection holds whose own seed it drops. On the Euclid-like set-ups 8 kept
        every selected row of the default selection and cost 0.66 of the CPU on a random-layout
        exposure; on the ground set-up (sigma_w = 0.6") it dropped 8% of the selected weight,
        so the default stays 5 (benchmarks/peers.md, 2026-12-17).
    object_cell_buffer : pixels between a stamp's edge and its cell's edge (objects mode); must
        exceed the deconvolution edge ringing (about 12 pixels for the Euclid-like set-up).
    cell_size : core size of a tile in pixels (tiles mode).
    cell_buffer : buffer in pixels around a tile core; must exceed a stamp half-width plus the
        deconvolution edge ringing.
    stamp_sigmas : stamp half-width in units of the weight width (docs/method.md 3: >= 4-5 s),
        counted from wherever the centroid may move: the stamp is widened by the largest
        centroid shift the measurement allows (``MAX_SHIFT_PIX``).
    detect : sep detection settings.
    psf_evaluation : ``"local"`` (default) or ``"centre"``. With a PSF model that varies across
        the exposure (``Exposure.psf_model``; docs/method.md section 12), ``"local"`` evaluates
        it at every cell's reference point (the seed detection, rounded to a pixel, for object
        cells; the core centre for tiles): the cell is deconvolved with that PSF, the
        reconvolution target is built from it, and the rows' PSF columns (psf_chi, psf_psm,
        p, ...) are measured on that target, so the KSB anisotropy is the PSF's at the galaxy.
        ``"centre"`` uses ``Exposure.psf_image`` (the PSF at the image centre) everywhere, the
        centre-only analysis that leaves the PSF pattern in the additive bias (for
        comparison). A constant PSF gives identical catalogues either way.
    interpolate_masked : fill masked pixels (noise-consistent interpolation) before
        MetaCalibration and flag only detections within ``mask_flag_radius`` of a masked pixel
        (docs/method.md section 12, ``masks.py``); False sets them to zero and flags every
        detection within the operator's response radius of them (the older behaviour).
    mask_flag_nsigma : the flagging radius in units of the PSF-broadened weight width
        sqrt(s^2 + sigma_PSF^2) (``masks.mask_flag_radius``).
    mask_flag_radius_pix : the flagging radius in image pixels, overriding mask_flag_nsigma.
    """

    step: float = 0.01
    target: str = "dilate"
    fixnoise: bool = True
    sigma_w_arcsec: float | str | None = None
    cells: str = "objects"
    seed_snr_min: float = 5.0
    object_cell_buffer: int = 20
    cell_size: int = 200
    cell_buffer: int = 40
    stamp_sigmas: float = 5.0
    detect: DetectConfig = dataclasses.field(default_factory=DetectConfig)
    psf_evaluation: str = "local"
    interpolate_masked: bool = True
    mask_flag_nsigma: float = 3.0
    mask_flag_radius_pix: float | None = None

    @classmethod
    def from_dict(cls, d: dict | None) -> "MetadetectConfig":
        d = dict(_checked_fields(cls, d, "metadetect config"))
        if "detect" in d and not isinstance(d["detect"], DetectConfig):
            d["detect"] = DetectConfig(**_checked_fields(DetectConfig, d["detect"],
                                                         "metadetect config: detect"))
        cfg = cls(**d)
        if cfg.cells not in ("objects", "tiles"):
            raise ValueError(f"metadetect config: cells must be 'objects' or 'tiles', "
                             f"got {cfg.cells!r}")
        if cfg.cell_size < 16 or cfg.cell_buffer < 0 or cfg.object_cell_buffer < 0:
            raise ValueError("metadetect config: cell_size must be >= 16 and the buffers >= 0")
        if not 0 < cfg.step < 0.1:
            raise ValueError(f"metadetect config: step must be in (0, 0.1), got {cfg.step}")
        if cfg.psf_evaluation not in PSF_EVALUATIONS:
            raise ValueError(f"metadetect config: psf_evaluation must be one of "
                             f"{PSF_EVALUATIONS}, got {cfg.psf_evaluation!r}")
        sw = cfg.sigma_w_arcsec
        if sw is not None and not (sw.lower() == "auto" if isinstance(sw, str)
                                   else 0 < sw < np.inf):
            raise ValueError(f"metadetect config: sigma_w_arcsec must be a positive finite "
                             f"number of arcsec or 'auto', got {cfg.sigma_w_arcsec!r}")
        if not (cfg.mask_flag_nsigma >= 0 and (cfg.mask_flag_radius_pix is None
                                               or cfg.mask_flag_radius_pix >= 0)):
            raise ValueError("metadetect config: mask_flag_nsigma and mask_flag_radius_pix must "
                             "be >= 0")
        return cfg


#: Python types a YAML value of a config field may have, by the field's annotation.
_FIELD_TYPES = {"float": (int, float), "int": (int,), "bool": (bool,), "str": (str,)}


def _checked_fields(cls, d, source: str) -> dict:
    """The mapping ``d`` of dataclass ``cls``'s fields, with every value of the annotated type
    (a one-line error naming the key otherwise: YAML turns ``step: abc`` into a string)."""
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise ValueError(f"{source}: must be a mapping of keys to values, got "
                         f"{type(d).__name__}")
    fields = {f.name: str(f.type) for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"{source}: unknown key(s) {sorted(unknown)}")
    for key, value in d.items():
        kinds = [k.strip() for k in fields[key].split("|")]
        if value is None and "None" in kinds:
            continue
        allowed = tuple(t for k in kinds for t in _FIELD_TYPES.get(k, ()))
        if kinds[0] in _FIELD_TYPES and (
                not isinstance(value, allowed)
                or (isinstance(value, bool) and bool not in allowed)):
            raise ValueError(f"{source}: {key} must be {' or '.join(kinds)}, got {value!r}")
    return d


def _unshear(x, y, inverse, xc, yc):
    """Map positions in a sheared image back through the MetaCalibration shear about (xc, yc);
    ``inverse`` is the shear's S^-1 (x, y order)."""
    dx, dy = inverse @ np.stack([x - xc, y - yc])
    return xc + dx, yc + dy


def cells(shape, cell_size: int, buffer: int):
    """Split an image of ``shape`` into cells: list of (core, extent) as (y0, y1, x0, x1).

    Cores tile the image without overlap. Every extent has the same shape, core + 2 buffer
    (or the whole image if smaller): at the image edges the extent is shifted inwards instead of
    clipped, so one set of MetaCalibration kernels serves every cell.
    """
    ny, nx = shape
    ey, ex = min(cell_size + 2 * buffer, ny), min(cell_size + 2 * buffer, nx)
    out = []
    for y0 in range(0, ny, cell_size):
        for x0 in range(0, nx, cell_size):
            core = (y0, min(y0 + cell_size, ny), x0, min(x0 + cell_size, nx))
            ext_y0 = min(max(y0 - buffer, 0), ny - ey)
            ext_x0 = min(max(x0 - buffer, 0), nx - ex)
            out.append((core, (ext_y0, ext_y0 + ey, ext_x0, ext_x0 + ex)))
    return out


def _shifted_inside(start, size, n):
    return min(max(start, 0), max(n - size, 0))


def object_cells(seeds_xy, shape, extent: int):
    """Square cells of side ``extent`` centred on each seed (x, y), shifted inwards at edges.

    Returns a list of extents (y0, y1, x0, x1), one per seed; the core of cell i is the Voronoi
    region of seed i (see :func:`_nearest_seed_owns`).
    """
    ny, nx = shape
    ey, ex = min(extent, ny), min(extent, nx)
    out = []
    for x, y in np.asarray(seeds_xy).reshape(-1, 2):
        y0 = _shifted_inside(int(round(y)) - ey // 2, ey, ny)
        x0 = _shifted_inside(int(round(x)) - ex // 2, ex, nx)
        out.append((y0, y0 + ey, x0, x0 + ex))
    return out


def _box_owns(core, ux, uy):
    """Detections (exposure pixels, unsheared) inside a tile core (y0, y1, x0, x1)."""
    return ((uy >= core[0] - 0.5) & (uy < core[1] - 0.5)
            & (ux >= core[2] - 0.5) & (ux < core[3] - 0.5))


def _owned(owns, inverse, centre, origin, x, y):
    """``owns`` applied to positions (x, y) of a sheared cell image: mapped back through the
    shear (``inverse`` = S^-1) about the cell ``centre`` (xc, yc), then shifted by the cell's
    ``origin`` (x0, y0) to exposure pixels."""
    ux, uy = _unshear(x, y, inverse, *centre)
    return owns(ux + origin[0], uy + origin[1])


def _nearest_seed_owns(candidates, index, ux, uy):
    """Detections whose nearest seed is ``candidates[index]`` (the Voronoi core of its cell).

    ``candidates`` (m, 2): the seeds that can be nearer than that one to a detection of its
    cell (:func:`cell_layout`); a brute-force search over them is a tenth of the cost of a
    k-d tree query per call.
    """
    d2 = ((np.asarray(ux)[:, None] - candidates[None, :, 0]) ** 2
          + (np.asarray(uy)[:, None] - candidates[None, :, 1]) ** 2)
    return np.argmin(d2, axis=1) == index


@functools.lru_cache(maxsize=8)
def _cached_operator(psf_bytes: bytes, psf_shape, psf_pixel_scale, pixel_scale, step, target):
    psf = np.frombuffer(psf_bytes, dtype=np.float64).reshape(psf_shape)
    # pad=8: the cell buffer already keeps FFT wrap-around away from the core.
    return MetacalOperator(psf, psf_pixel_scale, pixel_scale, step=step, target=target, pad=8)


def metacal_operator(exposure: Exposure, cfg: "MetadetectConfig") -> MetacalOperator:
    """The MetaCalibration operator of an exposure's PSF, reused across the exposures a process
    handles (matched variants and fields of one set-up share PSFs, and building the k-space
    kernels costs more than applying them to a cell)."""
    psf = np.ascontiguousarray(exposure.psf_image, dtype=np.float64)
    return _cached_operator(psf.tobytes(), psf.shape, float(exposure.psf_pixel_scale),
                            float(exposure.pixel_scale), float(cfg.step), cfg.target)


class Cell(NamedTuple):
    """One MetaCalibration cell: ``owns(ux, uy)`` selects the detections (unsheared exposure
    pixels) of its core, ``extent`` is (y0, y1, x0, x1) in the exposure, ``psf_xy`` the
    (x, y) where a varying PSF model is evaluated for it."""

    owns: Callable
    extent: tuple
    psf_xy: tuple


@dataclasses.dataclass(frozen=True)
class CellPSF:
    """The MetaCalibration operator of a cell, the KSB quantities of its reconvolution PSF
    (``PSF_COLUMNS``, image pixels; bsm_ml.measure.measure_psf) and the correlation factor of
    the size's noise (``T_noise_factor``, :func:`size_noise_factor`): the per-cell columns."""

    operator: MetacalOperator
    columns: dict


def size_noise_factor(operator: MetacalOperator, s_pix: float, t_psf_pix2: float,
                      shape=None) -> float:
    """``T_noise_factor``: the variance of a point source's fixed-weight size T in the
    correlated noise of the cell's MetaCalibration images over its white-noise value at the
    same pixel variance (docs/method.md 5.8): the operator's
    :meth:`~bsm_ml.metadetect.metacal.MetacalOperator.linear_noise_factor` of the size's
    linear response a = W(r) (r^2 - T*), W the weight of width ``s_pix`` (pixels), T* =
    ``t_psf_pix2`` (pixel^2), centred in an array of ``shape`` (default: the pattern out to
    6 s plus four paddings of the operator for its response).

    One number per operator, from the noshear map: a per-type value would move with the
    MetaCalibration step (the size cut would respond to it, not to a true shear)."""
    if shape is None:
        half = int(np.ceil(6 * s_pix)) + 4 * operator.pad
        shape = (2 * half + 1, 2 * half + 1)
    y, x = np.indices(shape)
    r2 = (x - shape[1] // 2) ** 2 + (y - shape[0] // 2) ** 2
    return operator.linear_noise_factor(np.exp(-r2 / (2 * s_pix**2)) * (r2 - t_psf_pix2))


def _cell_columns(operator: MetacalOperator, meta: dict, s_pix: float, shape=None) -> dict:
    """The per-cell columns of the rows: ``PSF_COLUMNS`` and ``T_noise_factor``."""
    return {**{k: meta[k] for k in PSF_COLUMNS},
            "T_noise_factor": size_noise_factor(operator, s_pix, meta["psf_T_pix2"], shape)}


@functools.lru_cache(maxsize=8)
def _exposure_cell_psf(operator: MetacalOperator, pixel_scale: float, sigma_w: float) -> CellPSF:
    psf = measure_psf(operator.psf_meta_image, psf_pixel_scale=operator.psf_pixel_scale,
                      image_pixel_scale=pixel_scale, sigma_w_arcsec=sigma_w)
    return CellPSF(operator, _cell_columns(operator, psf, sigma_w / pixel_scale))


#: Local-PSF operators kept per process: more than the 296 object cells of a 1000^2 exposure
#: (matched variants and the fields of a grid share cell positions, hence PSFs, and a smaller
#: cache evicts every operator before the next variant reuses it). Each entry holds ~1.9 MB
#: for a 255^2 PSF image and 67-pixel cells (measured with tracemalloc: its kernels for the
#: cell shape, which give its noise gains too, 0.9 MB; the PSF image, a view of the key's
#: bytes, and the reconvolution PSF, 0.5 MB each): up to ~1 GB per process when full.
_LOCAL_OPERATORS = 512


#: Truncation of the basis images' transform series (:func:`psf_dft_mapped`): far below the
#: per-cell one, so that their coefficient-weighted sum is as exact as a cell's own.
_BASIS_SERIES_TOL = 1e-4 * PSF_DFT_SERIES_TOL


@functools.lru_cache(maxsize=4)
def _basis_psf_transforms(model, pixel_scale, step, target, cell_shape):
    """A basis PSF model's basis images' transforms in the kernels of cells of ``cell_shape``
    (:meth:`MetacalOperator.psf_transforms`) and the basis images' sums: computed once per
    model, they give every cell's transforms as a weighted sum (:func:`cell_psf`)."""
    b = model.validity
    centre = model.image_at(0.5 * (b.xmin + b.xmax), 0.5 * (b.ymin + b.ymax))
    operator = MetacalOperator(centre, model.pixel_scale, pixel_scale, step=step, target=target,
                               pad=8, psf_transform="direct", gain_shape=cell_shape)
    basis = model.basis_images()
    den, num = operator.psf_transforms(cell_shape, basis, tol=_BASIS_SERIES_TOL)
    return den, num, basis.sum(axis=(1, 2))


class _NotKeyed:
    """An argument of a cached function that its cache key ignores (it follows from the
    arguments that are keyed)."""

    def __init__(self, value):
        self.value = value

    def __hash__(self):
        return 0

    def __eq__(self, other):
        return isinstance(other, _NotKeyed)


@functools.lru_cache(maxsize=_LOCAL_OPERATORS)
def _local_cell_psf(psf_bytes: bytes, psf_shape, psf_pixel_scale, pixel_scale, step, target,
                    sigma_w, cell_shape, transforms: _NotKeyed) -> CellPSF:
    psf = np.frombuffer(psf_bytes, dtype=np.float64).reshape(psf_shape)
    # No PSF k-table (the target's transform at the sheared frequencies is summed directly on
    # the cell's kernel grid), and the noise gains from the cell-shaped kernels: about a fifth
    # of the cost of an operator built the exposure's way (benchmarks/bench_psf_local.py).
    operator = MetacalOperator(psf, psf_pixel_scale, pixel_scale, step=step, target=target,
                               pad=8, psf_transform="direct", gain_shape=cell_shape)
    if transforms.value is not None:
        # ``transforms``: the PSF's transforms from a basis model, () -> (den, num).
        operator.set_psf_transforms(cell_shape, *transforms.value())
    # Build every kernel this cell shape needs (a gauss target's sigma builds a PSF k-table,
    # tens of MB: freed once they are built).
    operator.apply_all([np.zeros(cell_shape)])
    for t in MCAL_TYPES:
        operator.noise_gain(t)
    meta = measure_psf(operator.psf_meta_image, psf_pixel_scale=psf_pixel_scale,
                       image_pixel_scale=pixel_scale, sigma_w_arcsec=sigma_w)
    operator.release_psf_table()
    return CellPSF(operator, _cell_columns(operator, meta, sigma_w / pixel_scale, cell_shape))


def cell_psf(exposure: Exposure, cfg: "MetadetectConfig", sigma_w: float,
             cell: Cell | None = None) -> CellPSF:
    """The MetaCalibration operator and the PSF quantities of a cell (docs/method.md 4, 12).

    With a constant PSF model, ``cfg.psf_evaluation == "centre"`` or no ``cell``: those of
    ``exposure.psf_image`` (one operator per exposure, cached across exposures). Otherwise the
    PSF model at ``cell.psf_xy``: its operator (cached by the PSF image, so cells and matched
    variants with the same PSF share one) and the quantities of its reconvolution PSF.
    """
    model = exposure.psf_model
    if cell is None or cfg.psf_evaluation == "centre" or model.is_constant:
        return _exposure_cell_psf(metacal_operator(exposure, cfg), float(exposure.pixel_scale),
                                  float(sigma_w))
    psf = np.ascontiguousarray(model.image_at(*cell.psf_xy), dtype=np.float64)
    y0, y1, x0, x1 = cell.extent
    cell_shape = (y1 - y0, x1 - x0)
    transforms = None
    if model.basis_images() is not None and cfg.target == "dilate":
        # The transforms are linear in the PSF image: the basis images' transforms (once per
        # model) weighted by the cell's coefficients over the image's sum, instead of the
        # cell's own (half the cost of a cell operator; benchmarks/bench_psf_local.py).
        def transforms():
            den, num, sums = _basis_psf_transforms(model, float(exposure.pixel_scale),
                                                   float(cfg.step), cfg.target, cell_shape)
            c = model.coefficients(*cell.psf_xy)
            w = c / (c @ sums)
            return np.tensordot(w, den, 1), {t: np.tensordot(w, v, 1) for t, v in num.items()}
    return _local_cell_psf(psf.tobytes(), psf.shape, float(model.pixel_scale),
                           float(exposure.pixel_scale), float(cfg.step), cfg.target,
                           float(sigma_w), cell_shape, _NotKeyed(transforms))


def exposure_rng(exposure: Exposure, seed: int = 0) -> np.random.Generator:
    """A Generator for the noise fix of one exposure, from a run seed and the field id.

    Keyed on ``meta['field_id']`` (the exposure id if there is none): the matched variants of
    a simulated field share their pixel noise, and must share the noise-fix realisation too,
    or the +g/-g and rotation pairs stop cancelling noise (docs/method.md 11). The same exposure
    gets the same draws whatever order or worker processes it.
    """
    key = zlib.crc32(str(exposure.meta.get("field_id") or exposure.exposure_id).encode())
    return np.random.default_rng(np.random.SeedSequence([int(seed), key]))


#: Stamps measured per vectorised KSB call in :func:`run` (~6 MB of 27 x 27 stamps).
_STAMPS_PER_BATCH = 1024


#: Cells MetaCalibrated together (one sparse resampling product and one inverse FFT per type
#: and PSF for all of them; about 8 MB of arrays for 67-pixel cells). Batches of 64 cells were
#: slower on a loaded machine (their 60 MB of arrays leave the cache; benchmarks/peers.md).
_CELLS_PER_BATCH = 8


def _metacal_cells(cutouts: list, operators: list, unit_noises: list,
                   cfg: MetadetectConfig) -> list:
    """The MetacalResult of every cell, computed together for the cells that share an operator
    (:func:`metacalibrate_many`); in the order of ``cutouts``."""
    results = [None] * len(cutouts)
    groups = {}
    for i, op in enumerate(operators):
        groups.setdefault(id(op), []).append(i)
    for index in groups.values():
        mcs = metacalibrate_many([cutouts[i] for i in index], step=cfg.step, target=cfg.target,
                                 fixnoise=cfg.fixnoise, operator=operators[index[0]],
                                 unit_noises=[unit_noises[i] for i in index])
        for i, mc in zip(index, mcs):
            results[i] = mc
    return results


def _detect_cell(cell_exp: Exposure, mc, owns, ext, cfg: MetadetectConfig, size: int,
                 psf: CellPSF, bad: np.ndarray | None = None) -> list[dict]:
    """Detections and stamps of one cell's five MetaCalibration images ``mc`` (positions in
    cell pixels).

    ``owns(ux, uy)`` says which detections, mapped back through the MetaCalibration shear to
    exposure pixels, belong to this cell's core. Each part holds the kept detections' sep
    columns, their stamps (``size`` pixels) and what :func:`_measured_rows` needs; the moments
    are measured later for all cells of the exposure at once (one vectorised call instead of
    thousands of small ones). ``bad``: the cell's masked pixels when ``cell_exp`` has them
    filled (``masks.fill_masked``); detection and moments then exclude them as they are, not
    spread by the operator's response.
    """
    operator = psf.operator
    noise_variance = measurement_variance(mc.noise_variance)
    pixel_mask = mc.mask if bad is None else bad
    h, w = cell_exp.image.shape
    xc, yc = (w - 1) / 2.0, (h - 1) / 2.0
    out = []
    for i, mcal_type in enumerate(MCAL_TYPES):
        # The ownership test before sep's photometry, which then runs on the kept rows only.
        select = functools.partial(_owned, owns, operator.inverse_shear(mcal_type), (xc, yc),
                                   (ext[2], ext[0]))
        det = detect_arrays(mc.images[mcal_type], np.sqrt(noise_variance[mcal_type]),
                            pixel_scale=cell_exp.pixel_scale, zero_point=cell_exp.zero_point,
                            mask=pixel_mask, config=cfg.detect, select=select)
        if len(det["x"]) == 0:
            continue
        out.append(dict(det=det, positions=np.column_stack([det["x"], det["y"]]), image_index=i,
                        ext=ext, mcal_type=mcal_type, noise_variance=noise_variance[mcal_type],
                        psf=psf.columns))
    if out:
        # The stamps of the five images in one call.
        images = np.stack([mc.images[t] for t in MCAL_TYPES])
        counts = [len(p["positions"]) for p in out]
        stamps, stamp_masks, origins = cut_stamps(
            images, np.concatenate([p["positions"] for p in out]), size, mask=pixel_mask,
            image_index=np.repeat([p["image_index"] for p in out], counts))
        bounds = np.cumsum([0] + counts)
        for p, i0, i1 in zip(out, bounds[:-1], bounds[1:]):
            p.update(stamps=stamps[i0:i1], stamp_masks=stamp_masks[i0:i1],
                     origins=origins[i0:i1], centres=p["positions"] - origins[i0:i1])
    return out


def _measured_rows(parts: list[dict], shapes: dict, exposure_shape, size: int,
                   s_pix: float) -> dict:
    """Catalogue columns (arrays; positions in exposure pixels) of the parts of
    :func:`_detect_cell`, given the KSB measurement of their stamps (rows in part order).

    The columns of all parts are computed together: per part, a dozen small array operations
    cost more than the measurement.

    The Kron photometry of a galaxy larger than the cell is truncated at the cell edge; the
    science cut uses the fixed-weight flux and S/N, which the cell does not truncate.
    """
    counts = [len(p["centres"]) for p in parts]
    det = {c: np.concatenate([p["det"][c] for p in parts]) for c in parts[0]["det"]}
    origins = np.concatenate([p["origins"] for p in parts])
    ext = np.repeat(np.array([p["ext"] for p in parts], dtype=np.int64).reshape(-1, 4), counts,
                    axis=0)
    y0, x0 = ext[:, 0], ext[:, 2]
    rec = {c: v for c, v in det.items() if c not in ("x", "y", "flags")}
    rec.update({c: v for c, v in shapes.items() if c not in ("x", "y", "flags")})
    x_cell, y_cell = shapes["x"] + origins[:, 0], shapes["y"] + origins[:, 1]
    rec["x"], rec["y"] = x_cell + x0, y_cell + y0
    # sep's truncation flag refers to the cell's edge, which is not a property of the
    # galaxy and flips between sheared copies (it made 2% of the galaxies cross the cut
    # between 1p and 1m); keep it only where the stamp reaches the exposure's own edge.
    det_flags = det["flags"] & ~np.int64(FLAGS["IMAGE_EDGE"])
    x_exp, y_exp = origins[:, 0] + x0, origins[:, 1] + y0
    h_exp, w_exp = exposure_shape
    off_edge = ((x_exp < 0) | (y_exp < 0) | (x_exp + size > w_exp) | (y_exp + size > h_exp))
    det_flags[off_edge] |= FLAGS["IMAGE_EDGE"]
    rec["flags"] = det_flags | shapes["flags"]
    cell_shapes = {**shapes, "x": x_cell, "y": y_cell}
    if all(np.ndim(p["noise_variance"]) == 0 for p in parts):
        rec["snr_w"] = fixed_weight_snr(
            cell_shapes, np.repeat([float(p["noise_variance"]) for p in parts], counts), s_pix)
    else:  # variance maps: each sampled in its own cell
        bounds = np.cumsum([0] + counts)
        rec["snr_w"] = np.concatenate([
            fixed_weight_snr({k: v[i0:i1] for k, v in cell_shapes.items()},
                             p["noise_variance"], s_pix)
            for p, i0, i1 in zip(parts, bounds[:-1], bounds[1:])])
    rec["mcal_type"] = np.repeat(np.array([p["mcal_type"] for p in parts], dtype=object),
                                 counts)
    for key in parts[0]["psf"]:
        rec[key] = np.repeat(np.array([p["psf"][key] for p in parts], dtype=np.float64), counts)
    return rec


def _measure_parts(parts: list[dict], exposure_shape, size: int, pixel_scale: float,
                   sigma_w: float) -> dict:
    """KSB-measure the stamps of all parts in one vectorised call (docs/method.md 3); their
    catalogue columns.

    Each stamp is measured on its own (the centroid iteration freezes converged stamps), so
    the result does not depend on which stamps share the call.
    """
    shapes = measure_stamp_arrays(np.concatenate([p["stamps"] for p in parts]),
                                  pixel_scale=pixel_scale, sigma_w_arcsec=sigma_w,
                                  centres=np.concatenate([p["centres"] for p in parts]),
                                  masks=np.concatenate([p["stamp_masks"] for p in parts]))
    return _measured_rows(parts, shapes, exposure_shape, size, sigma_w / pixel_scale)


def measurement_variance(noise_variance: dict) -> dict:
    """The noise variance that detection thresholds and S/N use in each mcal type: the mean of
    each sheared pair (1p with 1m, 2p with 2m), the noshear image's own (docs/method.md 4.5).

    With an anisotropic reconvolution PSF the post-fix noise of a sheared image depends on the
    shear at first order (d ln var / d gamma_1 = 8.9 eps_PSF,1 for the Euclid-like Airy: the
    shear moves the dilated target against the anisotropic PSF it divides by), while a true
    shear leaves the noise alone. Thresholds and S/N relative to each image's own noise would
    then respond to the MetaCalibration step but not to the true shear, and so would every
    quantity that depends on them (detection footprints, Kron radii, r_half, the S/N cut and
    models using them). The pair mean has no first-order dependence on the step.
    """
    out = dict(noise_variance)
    for plus, minus in (("1p", "1m"), ("2p", "2m")):
        mean = 0.5 * (noise_variance[plus] + noise_variance[minus])
        out[plus] = out[minus] = mean
    return out


def fixed_weight_snr(shapes, noise_variance, s_pix: float) -> np.ndarray:
    """S/N of the fixed-weight flux: S[W I] / (sigma sqrt(S[W^2])), with S[W^2] = pi s^2.

    S[W I] = flux_w (1 - T/(2 s^2)) (the inverse of the flux_w definition). Unlike sep's Kron
    S/N it changes continuously with the image, so galaxies do not jump across an S/N cut
    between sheared copies (docs/method.md 11). ``noise_variance`` is the per-pixel variance of the
    image (scalar, one value per row, or a map sampled at the rounded centroid). ``shapes``: the
    columns of ``measure_stamps`` (a DataFrame or a dict of arrays).
    """
    flux_w, T_pix2, x, y = (np.asarray(shapes[c], dtype=float) for c in ("flux_w", "T_pix2",
                                                                          "x", "y"))
    sum_wi = flux_w * (1.0 - T_pix2 / (2 * s_pix**2))
    if np.ndim(noise_variance) == 0:
        var = float(noise_variance)
    elif np.ndim(noise_variance) == 1:  # one value per row
        var = np.asarray(noise_variance, dtype=float)
    else:
        h, w = np.shape(noise_variance)
        iy = np.clip(np.round(y).astype(int), 0, h - 1)
        ix = np.clip(np.round(x).astype(int), 0, w - 1)
        var = np.asarray(noise_variance)[iy, ix]
    return sum_wi / (np.sqrt(var * np.pi) * s_pix)


def cell_layout(exposure: Exposure, cfg: MetadetectConfig, sigma_w: float) -> list[Cell]:
    """The cells of an exposure (see ``MetadetectConfig.cells``), as :class:`Cell`.

    The PSF reference point of a tile is its core's centre; that of an object cell its seed
    detection rounded to the nearest pixel (the galaxy; rounding lets the matched variants of
    a field, whose seeds differ by fractions of a pixel, share the cell's PSF and operator).
    """
    if cfg.cells == "tiles":
        return [Cell(functools.partial(_box_owns, core), ext,
                     ((core[2] + core[3] - 1) / 2.0, (core[0] + core[1] - 1) / 2.0))
                for core, ext in cells(exposure.shape, cfg.cell_size, cfg.cell_buffer)]
    good = exposure.good_pixels()
    noise = np.sqrt(exposure.variance) if np.ndim(exposure.variance) == 0 else \
        np.sqrt(np.where(good, exposure.variance, np.inf))
    det = detect_arrays(np.where(good, exposure.image, 0.0), noise,
                        pixel_scale=exposure.pixel_scale, zero_point=exposure.zero_point,
                        mask=~good, config=cfg.detect)
    keep = np.isfinite(det["x"]) & np.isfinite(det["y"]) & (det["snr"] >= cfg.seed_snr_min)
    seeds = np.column_stack([det["x"][keep], det["y"][keep]])
    if len(seeds) == 0:
        return []
    extent = _stamp_pixels(cfg, sigma_w, exposure.pixel_scale) + 2 * cfg.object_cell_buffer
    # A detection of cell i lies inside the cell (moved by the shear by < 1 pixel), at most
    # the cell's diagonal from seed i, so a seed nearer to it lies within twice that of seed i.
    reach = 2.0 * (np.sqrt(2.0) * extent + 2.0)
    neighbours = cKDTree(seeds).query_ball_point(seeds, reach, return_sorted=True)
    return [Cell(functools.partial(_nearest_seed_owns, seeds[nb], nb.index(i)), ext,
                 (float(np.round(seeds[i, 0])), float(np.round(seeds[i, 1]))))
            for i, (nb, ext) in enumerate(zip(neighbours,
                                              object_cells(seeds, exposure.shape, extent)))]


def _stamp_pixels(cfg: MetadetectConfig, sigma_w: float, pixel_scale: float) -> int:
    """Stamp size: ``stamp_sigmas`` weight widths around any centroid the measurement accepts.

    sep's position of a blended or asymmetric galaxy can lie 2-3 pixels from its weighted
    centroid. A stamp of just 5 s around sep's position flagged STAMP_EDGE before
    CENTROID_SHIFT did, and the flag flipped between sheared copies (a selection flip, the
    heavy tail of sigma_m on the round-Airy grid).
    """
    return stamp_size(sigma_w, pixel_scale, cfg.stamp_sigmas, margin_pix=MAX_SHIFT_PIX)


def _apply_boost(cat: pd.DataFrame, boost) -> np.ndarray:
    """b per row: a number, an object with ``predict(catalogue)``, or a callable."""
    if hasattr(boost, "predict"):
        b = boost.predict(cat)
    elif callable(boost):
        b = boost(cat)
    else:
        return np.full(len(cat), float(boost))
    b = np.asarray(b, dtype=float)
    if b.shape != (len(cat),):
        raise ValueError(f"boost model returned shape {b.shape}, expected ({len(cat)},)")
    return b


def quality_flags(cat: pd.DataFrame, duplicate_dist_pix: float) -> np.ndarray:
    """Flag bits for rows that no estimator or model can use (``flags`` is OR-ed with them).

    - NONPOSITIVE_SNR: sep's S/N (``snr``) or ``snr_w`` not finite or <= 0 (a detection whose
      Kron flux came out <= 0; its log(S/N) feature is undefined).
    - NONPOSITIVE_RHALF: ``r_half_arcsec`` not finite or <= 0 (sep's flux_radius of 0).
    - DUPLICATE_CENTROID: a measured (weighted) centroid within ``duplicate_dist_pix`` pixels
      of a brighter (``flux_w``) detection of the same mcal type: two sep detections (deblender
      splits, or neighbouring cells) that converged on one galaxy (docs/method.md 11). The
      brightest of such a group stays unflagged, so the galaxy is counted once.

    ``cat``: the rows of one exposure (all five mcal types).
    """
    out = np.zeros(len(cat), dtype=np.int64)
    if not len(cat):
        return out
    column = {c: cat[c].to_numpy(dtype=float, na_value=np.nan)
              for c in ("snr", "snr_w", "r_half_arcsec", "x", "y", "flux_w")}
    with np.errstate(invalid="ignore"):
        out[~((column["snr"] > 0) & (column["snr_w"] > 0))] |= FLAGS["NONPOSITIVE_SNR"]
        out[~(column["r_half_arcsec"] > 0)] |= FLAGS["NONPOSITIVE_RHALF"]
    xy = np.column_stack([column["x"], column["y"]])
    brightness = np.nan_to_num(column["flux_w"], nan=-np.inf)
    for rows in pd.Series(np.arange(len(cat))).groupby(
            cat["mcal_type"].to_numpy(dtype=object)).indices.values():
        finite = rows[np.isfinite(xy[rows]).all(axis=1)]
        if len(finite) < 2:
            continue
        pairs = cKDTree(xy[finite]).query_pairs(duplicate_dist_pix, output_type="ndarray")
        if len(pairs):
            i, j = finite[pairs[:, 0]], finite[pairs[:, 1]]
            # Ties (equal flux_w) flag the later row, so exactly one of a pair stays.
            out[np.where(brightness[i] >= brightness[j], j, i)] |= FLAGS["DUPLICATE_CENTROID"]
    return out


def weight_width(exposure: Exposure, sigma_w_arcsec=None) -> tuple[float, str | None]:
    """The weight width (arcsec) for an exposure, and a note when a rule chose it.

    ``sigma_w_arcsec``: a positive number (used as is), ``"auto"`` (``SIGMA_W_AUTO_RULE``: the
    note says so), or None: the exposure's ``meta['sigma_w_arcsec']`` (header BSM
    SIGMA_W_ARCSEC of the project's files). None without that is an ExposureError: a survey
    image states no weight width, and none is assumed (docs/survey.md).
    """
    name = exposure.exposure_id or "exposure"
    if isinstance(sigma_w_arcsec, str) and sigma_w_arcsec.lower() == "auto":
        value = SIGMA_W_AUTO_FACTOR * psf_fwhm_arcsec(exposure.psf_image,
                                                      exposure.psf_pixel_scale)
        return value, f"{name}: sigma_w_arcsec = {value:.4g} ({SIGMA_W_AUTO_RULE})"
    if sigma_w_arcsec is not None:
        return float(sigma_w_arcsec), None
    if exposure.meta.get("sigma_w_arcsec") is not None:
        return float(exposure.meta["sigma_w_arcsec"]), None
    raise ExposureError(f"{name}: no weight width (the exposure has no meta['sigma_w_arcsec'], "
                        f"header BSM SIGMA_W_ARCSEC, and none was given); give sigma_w_arcsec "
                        f"in arcsec or 'auto' (--sigma-w ARCSEC or --sigma-w auto)")


def check_sky_level(exposure: Exposure) -> None:
    """Warn when an observed exposure (no truth) looks not sky-subtracted: its unmasked median
    above ``SKY_LEVEL_WARN_SIGMA`` noise sigma. MetaDetection never subtracts a background by
    itself (``bsm_ml.survey.subtract_background`` does, on request)."""
    if exposure.truth is not None:
        return      # a simulation: sky-free by construction
    level = exposure.sky_level_sigma()
    if abs(level) > SKY_LEVEL_WARN_SIGMA:
        warnings.warn(f"{exposure.exposure_id or 'exposure'}: the median of the unmasked pixels "
                      f"is {level:.3g} noise sigma, so the image does not look sky-subtracted; "
                      f"subtract a background first (--background, "
                      f"bsm_ml.survey.subtract_background)", UserWarning, stacklevel=3)


#: An observed image whose pixels scatter by more than this factor above or below the noise
#: its weight or variance map states (robust rms of image / sqrt(variance) outside [1/f, f])
#: gets a warning: a variance given as a weight, a weight of 1 / sigma instead of 1 / sigma^2,
#: or a map in other units. The correlated noise of a resampled coadd lowers the pixels'
#: scatter by tens of per cent, well inside the band; the noise fix and snr_w use the map.
NOISE_RATIO_WARN = 2.0


def check_noise_level(exposure: Exposure) -> None:
    """Warn when an observed exposure's (no truth) pixels do not scatter as its variance says:
    the robust rms (1.4826 x the median absolute deviation) of image / sqrt(variance) over the
    unmasked pixels is outside [1 / NOISE_RATIO_WARN, NOISE_RATIO_WARN]."""
    if exposure.truth is not None:
        return      # a simulation: the variance is the one its noise was drawn with
    good = exposure.good_pixels()
    if not good.any():
        return
    var = exposure.variance if np.ndim(exposure.variance) == 0 else exposure.variance[good]
    r = exposure.image[good] / np.sqrt(var)
    rms = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    if not 1.0 / NOISE_RATIO_WARN <= rms <= NOISE_RATIO_WARN:
        warnings.warn(f"{exposure.exposure_id or 'exposure'}: the unmasked pixels scatter by "
                      f"{rms:.3g} times the noise the weight or variance map states (robust rms "
                      f"of image / sqrt(variance)); check that the map is an inverse variance "
                      f"(--weight) or a variance (--variance) in the image's counts",
                      UserWarning, stacklevel=3)


#: The PSF-size check of an observed exposure (:func:`check_psf_size`): detections of
#: snr_w >= PSF_CHECK_SNR_MIN, at least PSF_CHECK_MIN_ROWS of them, and "smaller than the PSF"
#: meaning T_ratio < 1 - STAR_SIZE_FLOOR - PSF_CHECK_N_SIGMA sigma(T_ratio) (the star cut's 5%
#: PSF-size tolerance and a 5-sigma noise tail; docs/method.md 5.8). Fixed from the statistic,
#: not tuned on data.
PSF_CHECK_SNR_MIN = 20.0
PSF_CHECK_MIN_ROWS = 5
PSF_CHECK_N_SIGMA = 5.0


def check_psf_size(cat: pd.DataFrame, exposure: Exposure) -> None:
    """Warn when most bright detections of an observed exposure (no truth) are smaller than
    its PSF model. Nothing on the sky is smaller than the PSF (a star has T_ratio = 1), so that
    model is too large: its size, or its pixel scale (e.g. a PSFEx PSF_SAMP or a PSF image's
    PIXSCALE off by a factor). Cosmic rays and hot pixels are smaller too, hence "most"; a PSF
    model too small is not caught (galaxies are larger than the PSF anyway). Uses the unflagged
    noshear rows of snr_w >= PSF_CHECK_SNR_MIN (module constants)."""
    if exposure.truth is not None or not len(cat):
        return      # a simulation: its PSF is the one its images were drawn with
    rows = cat[(cat["mcal_type"] == "noshear") & (cat["flags"] == 0)
               & (cat["snr_w"] >= PSF_CHECK_SNR_MIN)]
    if len(rows) < PSF_CHECK_MIN_ROWS:
        return
    ratio = t_ratio(rows)
    with np.errstate(invalid="ignore"):
        smaller = ratio < 1.0 - STAR_SIZE_FLOOR - PSF_CHECK_N_SIGMA * t_ratio_err(rows)
    if smaller.sum() > len(rows) / 2:
        warnings.warn(f"{exposure.exposure_id or 'exposure'}: {int(smaller.sum())} of the "
                      f"{len(rows)} unflagged detections with snr_w >= {PSF_CHECK_SNR_MIN:g} are "
                      f"smaller than the PSF model (median T_ratio {np.nanmedian(ratio):.3g}; a "
                      f"star has 1): the PSF model is too large; check its size and its pixel "
                      f"scale (PSFEx PSF_SAMP, the PSF image's PIXSCALE)", UserWarning,
                      stacklevel=3)


def check_weight_width(sigma_w_arcsec: float, exposure: Exposure) -> None:
    """ExposureError unless the weight width is plausible for the exposure's pixels and PSF
    (``WEIGHT_WIDTH_MIN_PIX``, ``WEIGHT_WIDTH_MIN_PSF_FWHM``) and the PSF stamp reaches
    ``STAMP_EDGE_NSIGMA`` weight widths from its centre."""
    s_pix = sigma_w_arcsec / exposure.pixel_scale
    fwhm = psf_fwhm_arcsec(exposure.psf_image, exposure.psf_pixel_scale)
    name = exposure.exposure_id or "exposure"
    if not np.isfinite(sigma_w_arcsec):
        raise ExposureError(f"{name}: weight width sigma_w {sigma_w_arcsec!r} arcsec is not a "
                            f"finite number; check sigma_w_arcsec")
    if not s_pix >= WEIGHT_WIDTH_MIN_PIX:
        raise ExposureError(f"{name}: weight width sigma_w {sigma_w_arcsec:g} arcsec is "
                            f"{s_pix:.3g} image pixels of {exposure.pixel_scale:g} arcsec, below "
                            f"{WEIGHT_WIDTH_MIN_PIX}; check PIXSCALE and sigma_w_arcsec")
    if not sigma_w_arcsec >= WEIGHT_WIDTH_MIN_PSF_FWHM * fwhm:
        raise ExposureError(f"{name}: weight width sigma_w {sigma_w_arcsec:g} arcsec is below "
                            f"{WEIGHT_WIDTH_MIN_PSF_FWHM} x the PSF FWHM {fwhm:.3g} arcsec; "
                            f"give a wider sigma_w_arcsec (or check the PSF pixel scale)")
    # The PSF's moments are measured like a galaxy's (STAMP_EDGE_NSIGMA weight widths on
    # every side of its centre): a stamp too small for the weight would fail in the first
    # cell with a message about the measurement, not about the PSF file.
    psf_scale = exposure.psf_pixel_scale
    reach = (min(exposure.psf_image.shape) - 1) / 2.0        # PSF pixels, from the centre
    if not STAMP_EDGE_NSIGMA * sigma_w_arcsec / psf_scale <= reach * (1 + 1e-9):
        ny, nx = exposure.psf_image.shape
        raise ExposureError(f"{name}: the PSF stamp of {exposure.psf_model.source} ({ny} x {nx} "
                            f"pixels of {psf_scale:g} arcsec) is too small for the weight width "
                            f"sigma_w {sigma_w_arcsec:g} arcsec: its moments need "
                            f"{STAMP_EDGE_NSIGMA:g} sigma_w on every side of the centre; give "
                            f"sigma_w <= {np.floor(1e3 * reach * psf_scale / STAMP_EDGE_NSIGMA) / 1e3:g}"
                            f" arcsec or a "
                            f"PSF model with a larger stamp (PSFEx PSF_SIZE)")


def flag_radius_pix(exposure: Exposure, cfg: MetadetectConfig, sigma_w_arcsec: float) -> float:
    """The MASKED_NEIGHBOUR flagging radius in image pixels (``masks.mask_flag_radius``, or
    ``cfg.mask_flag_radius_pix``)."""
    if cfg.mask_flag_radius_pix is not None:
        return float(cfg.mask_flag_radius_pix)
    fwhm_pix = psf_fwhm_arcsec(exposure.psf_image, exposure.psf_pixel_scale) / exposure.pixel_scale
    return mask_flag_radius(sigma_w_arcsec / exposure.pixel_scale, fwhm_pix, cfg.mask_flag_nsigma)


def _filled(exposure: Exposure, bad: np.ndarray, rng: np.random.Generator) -> Exposure:
    """The exposure with its masked pixels filled (``masks.fill_masked``) and no mask; the
    interpolation width is the PSF's sigma (at least one pixel)."""
    fwhm_pix = psf_fwhm_arcsec(exposure.psf_image, exposure.psf_pixel_scale) / exposure.pixel_scale
    image, variance = fill_masked(exposure.image, exposure.variance, bad,
                                  max(1.0, fwhm_pix / 2.355), rng)
    out = exposure.cutout(0, exposure.shape[0], 0, exposure.shape[1])
    out.image, out.variance, out.mask = image, variance, None
    return out


def _sky_columns(cat: pd.DataFrame, wcs) -> dict:
    """ra, dec and the sky-frame polarisations of each row (bsm_ml/wcs.py); NaN without WCS."""
    if wcs is None or len(cat) == 0:
        return {c: np.full(len(cat), np.nan) for c in SKY_COLUMNS}
    from bsm_ml.wcs import local_jacobian, pixel_to_radec, sky_polarisation

    x, y = cat["x"].to_numpy(float), cat["y"].to_numpy(float)
    ra, dec = pixel_to_radec(wcs, x, y)
    jac = local_jacobian(wcs, x, y)
    out = {"ra": ra, "dec": dec}
    for pre in ("chi", "chi_corr"):
        out[f"{pre}1_sky"], out[f"{pre}2_sky"] = sky_polarisation(
            jac, cat[f"{pre}1"].to_numpy(float), cat[f"{pre}2"].to_numpy(float))
    return out


@single_threaded
def run(exposure: Exposure, *, boost=1.0, config=None, rng=None) -> pd.DataFrame:
    """MetaDetection catalogue (all five types) of one exposure, in the catalogue schema.

    Parameters
    ----------
    exposure : the image, its effective PSF and noise.
    boost : b of the correction chi_corr = chi - b P^sm p (docs/method.md 3): a number (1 = KSB,
        0 = none), or a model with ``predict(catalogue) -> b per row`` (e.g. a trained
        ``bsm_ml.surrogate`` model), or a callable of the catalogue. A model is evaluated on
        each catalogue's own rows, in all five catalogues, so the response includes it.
    config : MetadetectConfig or dict.
    rng : np.random.Generator for the correlated-noise fix (and the fresh noise of masked
        pixels); default ``exposure_rng(exposure)``.

    The weight width is ``config.sigma_w_arcsec`` (arcsec, or ``"auto"``: the rule is logged),
    else the exposure's ``meta['sigma_w_arcsec']``, else an ExposureError (:func:`weight_width`:
    no default), and must pass :func:`check_weight_width`. Masked pixels: ``MetadetectConfig.interpolate_masked``
    and ``masks.py``. Rows with |chi| > 1 or |chi_corr| > 1 are flagged CHI_OUT_OF_RANGE.
    """
    cfg = config if isinstance(config, MetadetectConfig) else MetadetectConfig.from_dict(config)
    rng = exposure_rng(exposure) if rng is None else rng
    sigma_w, note = weight_width(exposure, cfg.sigma_w_arcsec)
    if note:
        logger.info(note)
    check_sky_level(exposure)
    check_noise_level(exposure)
    check_weight_width(sigma_w, exposure)
    layout = cell_layout(exposure, cfg, sigma_w)
    # One noise-fix field for the whole exposure: a pixel gets the same noise in every cell
    # that contains it, whatever the cells are.
    unit_noise = rng.standard_normal(exposure.shape)
    bad = None if exposure.mask is None else ~exposure.good_pixels()
    bad = bad if bad is not None and bad.any() else None
    interpolate = bad is not None and cfg.interpolate_masked
    # Drawn after unit_noise, and only for masked exposures: unmasked ones keep their draws.
    source = _filled(exposure, bad, rng) if interpolate else exposure
    size = _stamp_pixels(cfg, sigma_w, exposure.pixel_scale)
    local = cfg.psf_evaluation == "local" and not exposure.psf_model.is_constant
    # Looked up once: the lookup hashes the PSF image, which costs per cell.
    shared_psf = None if local else cell_psf(exposure, cfg, sigma_w)
    parts, pending, n_pending = [], [], 0
    for b0 in range(0, len(layout), _CELLS_PER_BATCH):
        batch = layout[b0:b0 + _CELLS_PER_BATCH]
        # One operator for all cells of a constant PSF; one per cell of a varying one.
        psfs = [cell_psf(exposure, cfg, sigma_w, cell) for cell in batch] if local else \
            [shared_psf] * len(batch)
        cutouts = []
        for cell, psf in zip(batch, psfs):
            cell_exp = source.cutout(*cell.extent)
            # The cell's own PSF (with a varying model, not the exposure's centre PSF).
            cell_exp.psf_image = psf.operator.psf_image
            cell_exp.psf_pixel_scale = psf.operator.psf_pixel_scale
            cutouts.append(cell_exp)
        mcs = _metacal_cells(cutouts, [psf.operator for psf in psfs],
                             [unit_noise[y0:y1, x0:x1] for y0, y1, x0, x1 in
                              (cell.extent for cell in batch)], cfg)
        for j, (cell, cell_exp, mc, psf) in enumerate(zip(batch, cutouts, mcs, psfs)):
            y0, y1, x0, x1 = cell.extent
            new = _detect_cell(cell_exp, mc, cell.owns, cell.extent, cfg, size, psf,
                               bad=bad[y0:y1, x0:x1] if interpolate else None)
            pending.extend(new)
            n_pending += sum(len(p["centres"]) for p in new)
            # Measure in batches, so the stamps of a large exposure need not all be in memory.
            last = b0 + j == len(layout) - 1
            if pending and (last or n_pending >= _STAMPS_PER_BATCH):
                parts.append(_measure_parts(pending, exposure.shape, size,
                                            exposure.pixel_scale, sigma_w))
                pending, n_pending = [], 0
    if not parts:
        return empty_catalogue().assign(**{c: pd.Series(dtype="float64") for c in SKY_COLUMNS})
    # Columns as arrays: thousands of tiny DataFrames per exposure cost more than the
    # measurement, so one DataFrame is built per exposure.
    cat = pd.DataFrame({k: np.concatenate([part[k] for part in parts]) for k in parts[0]})
    model = exposure.psf_model
    if not model.is_constant:
        outside = model.extrapolated(cat["x"].to_numpy(), cat["y"].to_numpy())
        cat["flags"] = cat["flags"].to_numpy(np.int64) | np.where(
            outside, FLAGS["PSF_EXTRAPOLATED"], 0)
    meta = exposure.meta
    cat["exposure_id"] = exposure.exposure_id
    cat["field_id"] = str(meta.get("field_id", exposure.exposure_id))
    cat["noise_sigma"] = exposure.noise_sigma
    cat["pixel_scale"] = exposure.pixel_scale
    cat["sigma_w_arcsec"] = sigma_w
    cat["zero_point"] = exposure.zero_point
    cat["mcal_step"] = cfg.step
    with np.errstate(divide="ignore", invalid="ignore"):
        cat["mag_w"] = exposure.zero_point - 2.5 * np.log10(cat["flux_w"])
    for name in TRUTH_COLUMNS:
        if name in meta:
            cat[name] = meta[name]
    cat["flags"] = cat["flags"].to_numpy(np.int64) | quality_flags(cat, cfg.detect.duplicate_dist)
    cat["b_sm"] = _apply_boost(cat, boost)
    cat["chi_corr1"], cat["chi_corr2"] = correct(cat["chi1"], cat["chi2"], cat["psm11"],
                                                 cat["psm22"], cat["p1"], cat["p2"],
                                                 cat["b_sm"].to_numpy())
    flags = cat["flags"].to_numpy(np.int64).copy()
    radius = flag_radius_pix(exposure, cfg, sigma_w)
    if bad is not None:
        if not interpolate:
            # Zero-filled holes reach the operator's response radius plus the shear's move.
            ext = layout[0].extent
            radius += cell_psf(exposure, cfg, sigma_w).operator.mask_radius + abs(cfg.step) * 0.5 * np.hypot(
                ext[1] - ext[0], ext[3] - ext[2]) * 1.01 + 1.0
        near = masked_neighbour(bad, cat["x"].to_numpy(), cat["y"].to_numpy(), radius)
        flags[near] |= FLAGS["MASKED_NEIGHBOUR"]
    flags[chi_out_of_range(cat)] |= FLAGS["CHI_OUT_OF_RANGE"]
    cat["flags"] = flags
    cat["mask_flag_radius_pix"] = radius
    for name, values in _sky_columns(cat, exposure.wcs).items():
        cat[name] = values
    check_psf_size(cat, exposure)
    template = empty_catalogue()
    for name in template.columns:
        if name not in cat.columns:
            cat[name] = template[name].reindex(cat.index)
    return cat[list(COLUMNS) + list(TRUTH_COLUMNS)
               + [c for c in cat.columns if c not in COLUMNS and c not in TRUTH_COLUMNS]]
