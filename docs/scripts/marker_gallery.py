"""Render docs/figures/markers.png: a few simulated markers, magnified, with their truth.

    python docs/scripts/marker_gallery.py

Each panel is a crop of a real 1280x1024 render by cam0 of the default studio
(8-bit sensor, PSF sigma 0.6 px, 4x4 rays a pixel, shot and read noise). The
cross marks the projected sphere centre, the circle the silhouette-ellipse centre.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from datasets.geometry import CylinderOccluder, SceneFrame  # noqa: E402
from datasets.render import Optics, render_view  # noqa: E402
from datasets.rigs import default_studio  # noqa: E402
from datasets.sensor import Sensor  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "figures" / "markers.png"


def main() -> None:
    """Render the panels and write the figure."""
    cam = default_studio()[0]
    c = cam.center
    fwd = cam.R[2]
    right = cam.R[0]
    down = cam.R[1]

    def at(dist, dx=0.0):
        return c + fwd * dist + right * dx

    cases = []
    r = 0.0125
    sensor = Sensor()
    cases.append(("clean, 25 mm at 4.5 m", SceneFrame(positions=[at(4.5)], radius_m=r), sensor))
    cases.append(("saturated, 25 mm at 2 m",
                  SceneFrame(positions=[at(2.0)], radius_m=r), sensor))
    p = at(4.0)
    cases.append(("taped half (facing right)",
                  SceneFrame(positions=[p], radius_m=r, tape_axis=[right]), sensor))
    rod = CylinderOccluder(p - fwd * 0.6 + down * 0.2 + right * 0.004,
                           p - fwd * 0.6 - down * 0.2 + right * 0.004, 0.004)
    cases.append(("occluded by a rod (8 mm)",
                  SceneFrame(positions=[p], radius_m=r, occluders=(rod,)), sensor))
    cases.append(("two markers overlapping in depth",
                  SceneFrame(positions=[at(3.6, -0.004), at(4.2, 0.008)], radius_m=[r, r]),
                  sensor))
    cases.append(("14 mm at 6 m, 12-bit",
                  SceneFrame(positions=[at(6.0)], radius_m=0.007), Sensor(bit_depth=12)))

    fig, axes = plt.subplots(1, len(cases), figsize=(3.0 * len(cases), 3.4))
    for ax, (title, frame, sens) in zip(axes, cases):
        img, truth = render_view(cam, frame, np.random.default_rng(1), Optics(), sens)
        t = truth.iloc[0]
        half = 14 if "2 m" in title else 10
        cx, cy = int(round(t.x_proj)), int(round(t.y_proj))
        crop = img[cy - half:cy + half + 1, cx - half:cx + half + 1]
        extent = (cx - half - 0.5, cx + half + 0.5, cy + half + 0.5, cy - half - 0.5)
        im = ax.imshow(crop, cmap="gray", extent=extent, interpolation="nearest",
                       vmin=0, vmax=sens.max_dn)
        for _, row in truth.iterrows():
            ax.plot(row.x_proj, row.y_proj, "+", color="tab:red", ms=12, mew=1.5)
            ax.plot(row.x_ellipse, row.y_ellipse, "o", mfc="none", color="tab:cyan", ms=7)
        sat = " sat." if t.saturated else ""
        vis = truth.visible_fraction.min()
        ax.set_title(f"{title}\npeak {crop.max()} DN{sat}, visible {vis:.2f}",
                     fontsize=9)
        ax.set_xticks([]), ax.set_yticks([])
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02).ax.tick_params(labelsize=7)
    fig.suptitle("Simulated markers (cam0, 8-bit unless noted); + projected centre, "
                 "o silhouette-ellipse centre", fontsize=10)
    fig.tight_layout()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=110)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
