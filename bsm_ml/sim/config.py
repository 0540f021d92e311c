"""The simulation config (``bsm-ml simulate CONFIG.yaml``) and its per-field resolution.

Every key except ``n_fields``, ``seed`` and ``variants`` may be given per field, as

- a scalar: the same for every field;
- a list: cycled over the fields (field i takes item i mod len);
- a distribution drawn per field from the seeded Generator: ``{uniform: [a, b]}``,
  ``{normal: [mu, sigma]}`` or ``{choice: [v1, v2, ...]}``.

Keys and defaults (units in the names; see ``SimConfig``):

=========================  =================  ================================================
key                        default            meaning
=========================  =================  ================================================
setup                      euclid             euclid | ground | ground_gradient | gaussian
image_size                 500                image width = height, pixels
layout                     grid               grid (isolated) | random (blending)
grid_spacing_arcsec        9.0                grid step
density_factor             1.0                n_fac: random-layout count / population density;
                                              0 gives the grid layout (docs/method.md section 6)
edge_margin_arcsec         3.0                random layout: galaxies also this far outside
noise_factor               1.0                f_noise: multiplies the set-up's noise sigma
psf_e1, psf_e2             0.05, 0.0          PSF ellipticity (shear-like)
psf_size_scale             1.0                dilation of the PSF
psf_model_delta_e1/_e2     0.0                stored-PSF ellipticity error (image uses truth)
psf_model_delta_r2         0.0                stored-PSF size error Delta R^2 / R^2
psf_variation              null               PSF varying across the field: {e1: {x: .., y:
                                              .., xx: .., xy: .., yy: ..}, e2: {..}, size:
                                              {..}} (sim.psf.PSFVariation; psf_e1, psf_e2,
                                              psf_size_scale are the centre's values)
psf_model_degree           4                  degree of the PSFEx polynomial fitted to a
                                              varying PSF (the exposure's psf_model)
shear                      0.01               |g|; equal to the metacal step so selection
                                              noise cancels (docs/method.md section 11)
shear_angle_deg            [0.0, 45.0]        g = |g| (cos 2phi, sin 2phi); the default list
                                              alternates g1 and g2 fields, so m1 and m2 are
                                              both measured
lens_positions             false              also shear positions about the centre (costs
                                              noise pairing, docs/method.md section 11)
variants                   [shear_sign,       matched variants, product of shear_sign,
                           rotation]          rotation, psf_sign
n_fields                   4                  number of fields (at most ``MAX_FIELDS``)
seed                       0                  master seed (non-negative integer)
oversampling               null (set-up)      PSF image sampling: euclid/gaussian 5, ground 1
psf_stamp_size             null (set-up)      PSF image width, image pixels
sigma_w_arcsec             null (set-up)      weight width stored for later stages
bright_mag_limit           20.0               brightest galaxies
faint_mag_limit            29.0               faintest galaxies (random layout)
grid_faint_mag_limit       25.5               faintest galaxies on a grid: fainter ones would
                                              take grid cells but are never detected
faint_slope                null (= 0.3742)    d log10 N / dm fainter than m = 24.5
wcs_rotation_deg           0.0                TAN WCS of the images (centre ra 150, dec 2
                                              deg): position angle of +y from north
                                              through east; 0 = north up, east left
star_density_arcmin2       0.0                stars (point sources through the PSF) per
                                              arcmin^2 in the star magnitude range; 0: none
                                              (and no random draw, so fields are unchanged)
star_bright_mag            18.0               brightest stars
star_faint_mag             25.0               faintest stars
star_slope                 0.15               d log10 N / dm of the star counts
fft_wrap_tolerance         null               galaxy FFT boxes sized so that each periodic
                                              copy puts less than this many noise sigma
                                              into any stamp pixel (sim.scene.fft_box_sizes;
                                              e.g. 2.5e-5); null: GalSim's box (>= 128 px)
=========================  =================  ================================================

Seeds: field i is simulated from ``np.random.default_rng(field_seed(seed, i))``, a SeedSequence
child of the master seed, so a field does not depend on ``n_fields``, on the other fields or on
the number of processes. Per-field values are drawn from a separate child stream.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import yaml

__all__ = ["SimConfig", "field_seed", "DISTRIBUTIONS"]

DISTRIBUTIONS = ("uniform", "normal", "choice")

# Keys that describe the whole run and cannot vary per field.
_RUN_KEYS = ("n_fields", "seed", "variants")

# Keys whose value is itself a mapping (not a per-field distribution).
_MAPPING_KEYS = ("psf_variation",)

#: Largest ``n_fields`` of one config. Every field is resolved and recorded in
#: ``config_resolved.yaml`` before a run starts (about 0.5 kB and 0.2 ms per field), so a larger
#: run is split into several configs with distinct seeds instead.
MAX_FIELDS = 100_000


@dataclasses.dataclass
class SimConfig:
    """Simulation settings (module doc for the table of keys). After ``field_configs`` every
    per-field value is a scalar; before, it may be a list or a distribution mapping."""

    setup: object = "euclid"
    image_size: object = 500
    layout: object = "grid"
    grid_spacing_arcsec: object = 9.0
    density_factor: object = 1.0
    edge_margin_arcsec: object = 3.0
    noise_factor: object = 1.0
    psf_e1: object = 0.05
    psf_e2: object = 0.0
    psf_size_scale: object = 1.0
    psf_model_delta_e1: object = 0.0
    psf_model_delta_e2: object = 0.0
    psf_model_delta_r2: object = 0.0
    psf_variation: object = None
    psf_model_degree: object = 4
    shear: object = 0.01
    shear_angle_deg: object = dataclasses.field(default_factory=lambda: [0.0, 45.0])
    lens_positions: object = False
    variants: list = dataclasses.field(default_factory=lambda: ["shear_sign", "rotation"])
    n_fields: int = 4
    seed: int = 0
    oversampling: object = None
    psf_stamp_size: object = None
    sigma_w_arcsec: object = None
    bright_mag_limit: object = 20.0
    faint_mag_limit: object = 29.0
    grid_faint_mag_limit: object = 25.5
    faint_slope: object = None
    wcs_rotation_deg: object = 0.0
    star_density_arcmin2: object = 0.0
    star_bright_mag: object = 18.0
    star_faint_mag: object = 25.0
    star_slope: object = 0.15
    fft_wrap_tolerance: object = None

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict, source: str = "config") -> "SimConfig":
        """Build from a mapping; unknown keys and bad values raise ValueError naming them."""
        if d is None:
            d = {}
        if not isinstance(d, dict):
            raise ValueError(f"{source}: expected a mapping of keys, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {unknown}; known keys: {sorted(known)}")
        cfg = cls(**d)
        cfg._validate_run(source)
        # Resolve once now so that bad per-field values fail before any work is done.
        cfg.field_configs(source)
        return cfg

    @classmethod
    def from_yaml(cls, path) -> "SimConfig":
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such config file")
        try:
            d = yaml.safe_load(path.read_text())
        except yaml.YAMLError as err:
            raise ValueError(f"{path}: not valid YAML ({err})") from err
        return cls.from_dict(d, source=str(path))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    # -- per-field resolution ------------------------------------------------------------
    def field_configs(self, source: str = "config") -> list[tuple[str, int, "SimConfig"]]:
        """[(field_id, field_seed, scalar SimConfig)] for every field, validated."""
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(0,)))
        per_field = [f.name for f in dataclasses.fields(self) if f.name not in _RUN_KEYS]
        out = []
        for i in range(self.n_fields):
            values = {k: _resolve(k, getattr(self, k), i, rng, source) for k in per_field}
            cfg = dataclasses.replace(self, **values)
            cfg._validate_field(f"{source} (field {i})")
            out.append((f"f{i:06d}", field_seed(self.seed, i), cfg))
        return out

    def resolved_dict(self) -> dict:
        """What ``DIR/config_resolved.yaml`` holds: the config and every field's values."""
        fields = []
        for fid, seed, cfg in self.field_configs():
            d = {k: v for k, v in cfg.to_dict().items() if k not in _RUN_KEYS}
            fields.append({"field_id": fid, "seed": seed, **d})
        return {"config": self.to_dict(), "fields": fields}

    # -- validation ---------------------------------------------------------------------
    def _validate_run(self, source):
        from .scene import VARIANTS

        if not (_is_int(self.n_fields) and self.n_fields >= 1):
            raise ValueError(f"{source}: n_fields must be a positive integer, got "
                             f"{self.n_fields!r}")
        if self.n_fields > MAX_FIELDS:
            raise ValueError(f"{source}: n_fields = {self.n_fields} exceeds the limit of "
                             f"{MAX_FIELDS} fields per config; split the run into configs "
                             f"with distinct seeds")
        if not (_is_int(self.seed) and self.seed >= 0):
            raise ValueError(f"{source}: seed must be a non-negative integer, got {self.seed!r}")
        v = self.variants
        if not isinstance(v, (list, tuple)) or len(set(v)) != len(v) or not set(v) <= set(
                VARIANTS):
            raise ValueError(f"{source}: variants must be a list of distinct names from "
                             f"{list(VARIANTS)}, got {v!r}")

    def _validate_field(self, source):
        from .scene import SETUPS

        def fail(key, msg):
            raise ValueError(f"{source}: {key} {msg}, got {getattr(self, key)!r}")

        def number(key, low=None, high=None, low_open=False, optional=False, integer=False):
            v = getattr(self, key)
            if v is None and optional:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) \
                    or not np.isfinite(v):
                fail(key, "must be a finite number")
            if integer:
                if float(v) != int(v):
                    fail(key, "must be an integer")
                setattr(self, key, int(v))
            else:
                setattr(self, key, float(v))
            v = getattr(self, key)
            if low is not None and (v <= low if low_open else v < low):
                fail(key, f"must be {'>' if low_open else '>='} {low}")
            if high is not None and not v < high:
                fail(key, f"must be < {high}")

        if self.setup not in SETUPS:
            fail("setup", f"must be one of {sorted(SETUPS)}")
        if self.layout not in ("grid", "random"):
            fail("layout", "must be 'grid' or 'random'")
        if not isinstance(self.lens_positions, bool):
            fail("lens_positions", "must be true or false")
        number("image_size", 16, integer=True)
        number("grid_spacing_arcsec", 0, low_open=True)
        number("density_factor", 0)
        number("edge_margin_arcsec", 0)
        number("noise_factor", 0, low_open=True)
        for key in ("psf_e1", "psf_e2", "psf_model_delta_e1", "psf_model_delta_e2"):
            number(key, -1, 1, low_open=True)
        if not np.hypot(self.psf_e1, self.psf_e2) < 1:
            fail("psf_e1", "and psf_e2 must have |e| < 1")
        number("psf_size_scale", 0, low_open=True)
        number("psf_model_delta_r2", -1, low_open=True)
        number("psf_model_degree", 0, 11, integer=True)
        from .psf import PSFVariation

        try:
            PSFVariation.from_dict(self.psf_variation, f"{source}: psf_variation")
        except ValueError as err:
            raise ValueError(str(err)) from None
        number("shear", 0, 1)
        number("shear_angle_deg")
        number("oversampling", 1, optional=True, integer=True)
        number("psf_stamp_size", 3, optional=True, integer=True)
        number("sigma_w_arcsec", 0, low_open=True, optional=True)
        number("bright_mag_limit")
        number("faint_mag_limit", self.bright_mag_limit, 32.0, low_open=True)
        number("grid_faint_mag_limit", self.bright_mag_limit, 32.0, low_open=True)
        number("faint_slope", optional=True)
        number("wcs_rotation_deg")
        number("star_density_arcmin2", 0)
        number("star_bright_mag")
        number("star_faint_mag", self.star_bright_mag, 32.0, low_open=True)
        number("star_slope")
        number("fft_wrap_tolerance", 0, 1, low_open=True, optional=True)


def field_seed(seed: int, index: int) -> int:
    """The seed of field ``index``: a 63-bit integer from SeedSequence(seed) child (1, index)."""
    state = np.random.SeedSequence(seed, spawn_key=(1, index)).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _resolve(key, spec, index, rng, source):
    """The value of ``key`` for field ``index`` (module doc for the accepted forms)."""
    if isinstance(spec, (list, tuple)):
        if not spec:
            raise ValueError(f"{source}: {key} is an empty list")
        return spec[index % len(spec)]
    if isinstance(spec, dict) and key in _MAPPING_KEYS:
        return spec
    if isinstance(spec, dict):
        if len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
            raise ValueError(f"{source}: {key} must be a value, a list or one of "
                             f"{{uniform: [a, b]}}, {{normal: [mu, sigma]}}, "
                             f"{{choice: [...]}}, got {spec!r}")
        (kind, args), = spec.items()
        if not isinstance(args, (list, tuple)) or not args:
            raise ValueError(f"{source}: {key}: {kind} needs a list of parameters, got {args!r}")
        if kind == "choice":
            return args[int(rng.integers(len(args)))]
        if len(args) != 2 or not all(isinstance(a, (int, float)) for a in args):
            raise ValueError(f"{source}: {key}: {kind} needs two numbers, got {args!r}")
        if kind == "uniform":
            if not args[0] <= args[1]:
                raise ValueError(f"{source}: {key}: uniform needs a <= b, got {args!r}")
            return float(rng.uniform(*args))
        if not args[1] >= 0:
            raise ValueError(f"{source}: {key}: normal needs sigma >= 0, got {args!r}")
        return float(rng.normal(*args))
    return spec
