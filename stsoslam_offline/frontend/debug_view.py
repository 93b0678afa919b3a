"""One scan with its extracted lines and corners as a PNG (``stsoslam-offline features``)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from stsoslam_offline.errors import OutputError
from stsoslam_offline.frontend.extract import Features
from stsoslam_offline.types import Scan


def render_features(scan: Scan, features: Features, out_png: Path | str, title: str | None = None,
                    dpi: int = 120) -> Path:
    """Draw the scan's returns (robot frame), its line segments and corners with 2-sigma ellipses.

    Args:
        scan: the scan the features came from.
        features: ``extract_features(scan, cfg)``.
        out_png: output file; written atomically (temp file in the same folder, then rename).
        title: figure title (default: the scan's stamp and source).
        dpi: resolution.
    Returns:
        The written path.
    Raises:
        OutputError: the file cannot be written.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    out_png = Path(out_png)
    pts = scan.points('robot')
    fig, ax = plt.subplots(figsize=(7, 7))
    try:
        ax.plot(pts[:, 0], pts[:, 1], '.', ms=3, color='0.55', label=f'returns ({pts.shape[0]})')
        ax.plot([0], [0], marker=(3, 0, -90), ms=12, color='k', ls='none', label='robot')
        lines = features.lines
        for k in range(len(lines)):
            e = lines.endpoints[k]
            ax.plot(e[:, 0], e[:, 1], '-', lw=2.2, color=f'C{k % 10}',
                    label=None if k else f'lines ({len(lines)})')
            mid = e.mean(0)
            ax.annotate(f'{k}', mid, fontsize=7, color=f'C{k % 10}')
        c = features.corners
        if len(c):
            ax.plot(c.xy[:, 0], c.xy[:, 1], 'rs', mfc='none', ms=8, mew=1.5,
                    label=f'corners ({len(c)})')
            for p, cov in zip(c.xy, c.cov_xy):
                w, v = np.linalg.eigh(cov)
                w = np.sqrt(np.maximum(w, 0.0)) * 2.0 * 2.0     # 2-sigma full axes
                ang = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
                ax.add_patch(Ellipse(p, max(w[1], 0.02), max(w[0], 0.02), angle=ang, fill=False,
                                     color='r', lw=0.8))
        ax.set_aspect('equal')
        ax.grid(True, lw=0.3)
        ax.set_xlabel('x (robot frame) [m]')
        ax.set_ylabel('y [m]')
        ax.set_title(title if title is not None else f'scan t={scan.stamp:.3f} s  ({scan.source})',
                     fontsize=9)
        ax.legend(loc='best', fontsize=8)
        fd, tmp = tempfile.mkstemp(prefix='.' + out_png.name, suffix='.png', dir=out_png.parent)
        os.close(fd)
        try:
            fig.savefig(tmp, dpi=dpi)
            os.replace(tmp, out_png)
        except OSError as err:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise OutputError(f'{out_png}: cannot write image: {err.strerror or err}',
                              path=str(out_png)) from err
    except FileNotFoundError as err:
        raise OutputError(f'{out_png}: folder does not exist', path=str(out_png)) from err
    finally:
        plt.close(fig)
    return out_png
