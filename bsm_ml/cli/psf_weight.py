"""The PSF ellipticity a fixed-weight measurement sees, versus the weight width.

    python -m bsm_ml.cli.psf_weight ground_gradient --e1 0.05 --sigma-w 0.3 0.45 0.6 0.9 1.5

The command-line glue of ``bsm_ml.report.psf_weight`` (docs/method.md 3, 6).
"""

from __future__ import annotations

import argparse

from bsm_ml.report.psf_weight import psf_ellipticity_vs_weight
from bsm_ml.sim.scene import SETUPS

__all__ = ["main"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("setup", choices=sorted(SETUPS))
    ap.add_argument("--e1", type=float, default=0.05)
    ap.add_argument("--sigma-w", type=float, nargs="+", default=[0.3, 0.45, 0.6, 0.9, 1.5],
                    help="weight widths, arcsec")
    args = ap.parse_args(argv)
    print(f"{'sigma_w [arcsec]':>16s} {'chi*_1':>9s} {'eps*_1':>9s}")
    for r in psf_ellipticity_vs_weight(args.setup, args.sigma_w, e1=args.e1):
        print(f"{r['sigma_w_arcsec']:16.2f} {r['psf_chi1']:9.5f} {r['eps1']:9.5f}")


if __name__ == "__main__":
    main()
