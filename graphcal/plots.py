"""The figures: residuals.png (the seed's Figure 9: residual histograms, orientation chart) and
cross_section.png (Figure 8: a slab through a facade before and after).

matplotlib's Agg canvas only (no pyplot global state); imported lazily, so a calibration without
figures never loads matplotlib.
"""

from __future__ import annotations

import os

import numpy as np
from numpy.typing import ArrayLike, NDArray

from graphcal.io.atomic import atomic_path
from graphcal.result import CalibrationResult
from graphcal.sections import SectionPlane, section_coordinates

Array = NDArray[np.float64]

RESIDUALS_FILE = "residuals.png"
CROSS_SECTION_FILE = "cross_section.png"
# A fixed qualitative palette (Okabe-Ito, then Tableau), indexed by run: the seed's Figure 6
# colours the common cloud by run so that misaligned strips stand out.
RUN_PALETTE = np.array(
    [
        [230, 159, 0],
        [86, 180, 233],
        [0, 158, 115],
        [240, 228, 66],
        [0, 114, 178],
        [213, 94, 0],
        [204, 121, 167],
        [148, 103, 189],
        [140, 86, 75],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    dtype=np.uint8,
)


def residual_bin_edges(*residuals_m: ArrayLike, bins: int = 41, quantile: float = 0.99) -> Array:
    """Common histogram edges (metres) for several residual sets, symmetric about zero.

    The range is the given quantile of \\|r\\| over all sets, so that a few outliers do not
    squash the histogram; pass the same edges for before and after to compare them.
    """
    values = [np.abs(np.asarray(r, dtype=np.float64).reshape(-1)) for r in residuals_m]
    values = [v[np.isfinite(v)] for v in values]
    stacked = np.concatenate(values) if values else np.zeros(0)
    half = float(np.quantile(stacked, quantile)) if stacked.size else 0.0
    if not half > 0.0:
        half = 0.01
    return np.linspace(-half, half, int(bins) + 1)



def normal_orientation(normals: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Azimuth and inclination of normals, each flipped to point up (a normal's sign is arbitrary).

    Parameters
    ----------
    normals : (M, 3) float64, local ENU.

    Returns
    -------
    azimuth_rad (M,) clockwise from north; inclination_deg (M,) angle from the vertical (0 for a
    horizontal surface such as a road or flat roof, 90 for a facade).
    """
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    n = np.where(n[:, 2:3] < 0.0, -n, n)
    azimuth = np.mod(np.arctan2(n[:, 0], n[:, 1]), 2.0 * np.pi)
    inclination = np.degrees(np.arccos(np.clip(n[:, 2], -1.0, 1.0)))
    return azimuth, inclination


def plot_residuals(result: CalibrationResult, path: str | os.PathLike[str], bins: int = 41) -> None:
    """The seed's Figure 9 as a PNG, written atomically.

    Left: histograms of the residuals before and after, in mm, on common bins. Right: orientation
    chart of the observations, the correspondence normals (result.normals, ENU) as azimuth
    (clockwise from north) and inclination from the vertical (centre: horizontal surfaces,
    rim: facades), coloured by \\|residual after\\| when there is one per normal.
    """
    from matplotlib.figure import Figure  # the Agg canvas; no pyplot global state

    before = np.asarray(result.residuals_before_m, dtype=np.float64).reshape(-1)
    after = np.asarray(result.residuals_after_m, dtype=np.float64).reshape(-1)
    before, after = before[np.isfinite(before)], after[np.isfinite(after)]
    edges_mm = residual_bin_edges(before, after, bins=bins) * 1000.0

    fig = Figure(figsize=(12.0, 5.0), dpi=100, layout="constrained")
    ax = fig.add_subplot(1, 2, 1)
    std_b, std_a = result.residual_std_before_m, result.residual_std_after_m
    ax.hist(before * 1000.0, bins=edges_mm, color="#E69F00", alpha=0.6,
            label=f"before (std {std_b * 1000.0:.1f} mm, n={before.size})")  # fmt: skip
    ax.hist(after * 1000.0, bins=edges_mm, color="#0072B2", alpha=0.6,
            label=f"after (std {std_a * 1000.0:.1f} mm, n={after.size})")  # fmt: skip
    ax.set_xlabel("residual [mm]")
    ax.set_ylabel("observations")
    ax.set_title("Histogram of residues")
    ax.legend(loc="upper right")

    polar = fig.add_subplot(1, 2, 2, projection="polar")
    polar.set_theta_zero_location("N")
    polar.set_theta_direction(-1)
    azimuth, inclination = normal_orientation(result.normals)
    if azimuth.size:
        keep = np.unique(np.linspace(0, azimuth.size - 1, min(azimuth.size, 20_000)).astype(int))
        per_normal = np.asarray(result.residuals_after_m, dtype=np.float64).reshape(-1)
        if per_normal.size == azimuth.size:
            artist = polar.scatter(azimuth[keep], inclination[keep], s=6, alpha=0.6,
                                   c=np.abs(per_normal[keep]) * 1000.0, cmap="viridis")  # fmt: skip
            fig.colorbar(artist, ax=polar, shrink=0.7, label="|residual after| [mm]")
        else:
            polar.scatter(azimuth[keep], inclination[keep], s=6, alpha=0.6, color="#0072B2")
    polar.set_rlim(0.0, 90.0)
    polar.set_rticks([30.0, 60.0, 90.0])
    polar.set_title(
        f"Orientation of the observations (n={azimuth.size})\n"
        "radius: inclination of the normal [deg]"
    )

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")



def plot_cross_section(before: dict[str, Array], after: dict[str, Array], plane: SectionPlane,
                       path: str | os.PathLike[str], title: str = "",
                       zoom_m: float = 0.15) -> None:
    """The seed's Figure 8 as a PNG, written atomically: a vertical slab through a facade,
    before (left) and after (right) the adjustment, every run in its own colour; below, the
    facade itself at centimetre scale (within zoom_m of it), where misaligned strips part.

    before, after : run name -> (N, 3) local ENU points of the slab (see
    :func:`graphcal.sections.select_cross_section`); plane : the section plane, its origin on
    the facade.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12.0, 8.0), dpi=100, layout="constrained")
    axes = fig.subplots(2, 2, height_ratios=[1.0, 1.6])
    sections = {stage: {run: section_coordinates(p, plane.origin, plane.normal)
                        for run, p in clouds.items()}
                for stage, clouds in (("before", before), ("after", after))}
    every = np.concatenate([sh for stage in sections.values() for sh in stage.values()])
    if not len(every):
        every = np.zeros((1, 2))
    near = every[np.abs(every[:, 0]) <= zoom_m]
    z_range = (near[:, 1].min(), near[:, 1].max()) if len(near) else (every[:, 1].min(),
                                                                        every[:, 1].max())
    for column, (stage, runs) in enumerate(sections.items()):
        full, zoom = axes[0, column], axes[1, column]
        for i, (run, sh) in enumerate(runs.items()):
            color = RUN_PALETTE[i % len(RUN_PALETTE)] / 255.0
            full.scatter(sh[:, 0], sh[:, 1], s=0.5, color=color,
                         label=run if len(sh) else f"_{run}", rasterized=True)
            at_facade = np.abs(sh[:, 0]) <= zoom_m
            zoom.scatter(sh[at_facade, 0] * 100.0, sh[at_facade, 1], s=1.0, color=color,
                         rasterized=True)
        lo, hi = np.quantile(every, [0.002, 0.998], axis=0)  # a stray point does not zoom out
        full.set_xlim(lo[0] - 0.5, hi[0] + 0.5)
        full.set_ylim(lo[1] - 0.5, hi[1] + 0.5)
        full.set_aspect("equal", adjustable="box")
        full.set_title(f"{stage} the adjustment")
        full.set_xlabel("across the facade [m]")
        zoom.set_xlim(-zoom_m * 100.0, zoom_m * 100.0)
        zoom.set_ylim(*z_range)
        zoom.set_xlabel("distance from the facade [cm]")
        zoom.set_title(f"{stage}: the facade, within {zoom_m * 100:.0f} cm")
        full.set_ylabel("height [m]")
        zoom.set_ylabel("height [m]")
    # A legend of every run outgrows its axes past a dozen (a spinning drive has dozens of
    # chunks): constrained layout then collapses the axes, and the colours repeat anyway.
    shown = sum(len(sh) > 0 for sh in sections["after"].values())
    if 0 < shown <= len(RUN_PALETTE):
        axes[0, 1].legend(loc="upper right", markerscale=10, fontsize="small")
    elif shown:
        axes[0, 1].set_title(f"after the adjustment ({shown} runs; the colours repeat after "
                             f"{len(RUN_PALETTE)})")
    fig.suptitle(title or "Cross-section through the densest facade")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
