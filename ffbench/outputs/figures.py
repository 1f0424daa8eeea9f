"""What every figure shares: writing a PNG (atomically, or staged for a later move) and a legend outside the axes."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402

from ..files import atomic_path  # noqa: E402


def _write_png(fig, path: Path, staged_for: Path | None) -> None:
    """`save`'s writing: atomically, or straight into a staged file whose errors name its target."""
    try:
        if staged_for is None:
            with atomic_path(path) as tmp:
                fig.savefig(tmp, dpi=110, format="png")
        else:
            try:
                fig.savefig(path, dpi=110, format="png")
            except OSError as exc:
                raise OSError(exc.errno, exc.strerror or str(exc), str(staged_for)) from None
    finally:
        plt.close(fig)


def _legend_outside(ax, **kw) -> None:
    """The axes' legend on their right, outside the plot: it never covers the data."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, frameon=False, **kw)
